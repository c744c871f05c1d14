"""Test-wide Hypothesis settings: which examples the property tests draw, and how many.

Three profiles, chosen from the environment when the test session starts:

* ``dev`` (the default): a fresh random seed every run, so every run explores new
  networks. A failure prints the seed to rerun it with (``--hypothesis-seed=N``), and
  Hypothesis replays the failing example from its local database (``.hypothesis/``).
* ``ci`` (``CI`` set, e.g. ``CI=true``; empty, ``0`` or ``false`` count as unset):
  derandomized, the same examples every run, so a CI result is reproducible and a red
  build is not a fluke of the seed.
* ``random`` (``SENSOPT_TEST_RANDOM=1``, which wins over ``CI``): a random seed and 10x
  the examples, for a longer hunt before a release or after touching the bound engine.

Property tests state their example counts relative to Hypothesis's default of 100
(``tests/test_bounds.py``: ``scaled``), so a profile's ``max_examples`` scales them all.
``--hypothesis-profile=NAME`` on the pytest command line overrides the choice.
"""
import os

from hypothesis import settings

from sensopt.core.workers import passive_openmp

# the suite runs as the command line does: OpenMP threads sleep between torch's parallel
# regions (set before any test module imports torch; see sensopt.core.workers)
passive_openmp()

# Explicit parents: Hypothesis itself loads its built-in "ci" profile whenever CI is in the
# environment, and a profile registered without a parent would inherit from that.
_default = settings.get_profile("default")
settings.register_profile("dev", _default, deadline=None)
settings.register_profile("ci", settings.get_profile("ci"), derandomize=True, deadline=None)
settings.register_profile("random", _default, derandomize=False, max_examples=1000,
                          deadline=None, print_blob=True)


def _flag(name: str) -> bool:
    """An environment flag is on unless unset, empty, 0 or false."""
    return os.environ.get(name, "").strip().lower() not in ("", "0", "false", "no")


def _profile() -> str:
    if _flag("SENSOPT_TEST_RANDOM"):
        return "random"
    return "ci" if _flag("CI") else "dev"


def pytest_configure(config):
    # a profile named on the command line is Hypothesis's own to load; otherwise ours
    if not config.getoption("hypothesis_profile", default=None):
        settings.load_profile(_profile())


def pytest_sessionstart(session):
    # results a test writes without naming a file go to a session folder, never the user's
    if "SENSOPT_RESULTS" not in os.environ:
        import tempfile

        os.environ["SENSOPT_RESULTS"] = tempfile.mkdtemp(prefix="sensopt-test-results-")
