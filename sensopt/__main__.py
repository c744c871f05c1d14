"""``python -m sensopt``: the command line, with the working folder taken off ``sys.path``
before anything else is imported (see sensopt/_entry.py)."""
import sys

from ._entry import drop_working_folder

drop_working_folder()

from .cli import main  # noqa: E402  (after the working folder is gone)

sys.exit(main())
