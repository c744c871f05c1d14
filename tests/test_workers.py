"""One-thread worker pools: the children see one-thread BLAS/OpenMP pools, the parent's
environment comes back unchanged."""
import os
import sys

import pytest

from sensopt.workers import THREAD_VARIABLES, one_thread_pool


def _env(_):
    return {k: os.environ.get(k) for k in THREAD_VARIABLES}


def test_workers_get_one_thread_and_the_parent_keeps_its_environment(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    with one_thread_pool(1) as pool:
        seen = pool.submit(_env, 0).result()
    assert seen == {k: "1" for k in THREAD_VARIABLES}
    assert os.environ["OMP_NUM_THREADS"] == "7" and "OPENBLAS_NUM_THREADS" not in os.environ


#: a selectors.py that a spawned child would import from its working folder (it marks that,
#: then hands over the standard library's module so the child still runs)
PLANTED = """\
import sys
open({marker!r}, "w").close()
del sys.modules["selectors"]
_saved = sys.path[:]
sys.path[:] = [p for p in sys.path if p not in ("", {here!r})]
import selectors as _real
sys.path[:] = _saved
sys.modules["selectors"] = _real
"""


def _nothing():
    return None


@pytest.mark.skipif(sys.version_info < (3, 11), reason="PYTHONSAFEPATH is Python 3.11's")
def test_workers_never_import_from_the_working_folder(tmp_path, monkeypatch):
    import multiprocessing

    marker = tmp_path / "imported"
    (tmp_path / "selectors.py").write_text(PLANTED.format(marker=str(marker), here=str(tmp_path)))
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("PYTHONSAFEPATH", raising=False)
    # the control: a plain spawned child does import it (else this Python shows nothing)
    child = multiprocessing.get_context("spawn").Process(target=_nothing)
    child.start()
    child.join(60)
    if not marker.exists():
        pytest.skip("a spawned child of this Python imports no selectors.py from its working folder")
    marker.unlink()
    with one_thread_pool(1) as pool:
        assert pool.submit(_env, 0).result() == {k: "1" for k in THREAD_VARIABLES}
    assert not marker.exists(), "a worker imported selectors.py from the working folder"
    assert "PYTHONSAFEPATH" not in os.environ  # the parent's environment is as it was
