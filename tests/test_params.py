"""Parameter checks: the domain of every parameter, and the memory rule behind sizes."""
from __future__ import annotations

import contextlib
import math
import os
import signal

import pytest

import sensopt.core.params as params
from sensopt.core.params import ParameterError


def test_memory_limit_rule(monkeypatch):
    ram = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    assert 0 < params.memory_limit() <= ram // 2
    import resource

    monkeypatch.setattr(resource, "getrlimit", lambda which: (2**31, resource.RLIM_INFINITY))
    assert params.memory_limit() <= 2**30
    monkeypatch.setattr(resource, "getrlimit", lambda which: (resource.RLIM_INFINITY,) * 2)
    monkeypatch.setattr(params, "_cgroup_memory_limit", lambda: None)

    def no_sysconf(name):
        raise ValueError(name)

    monkeypatch.setattr(os, "sysconf", no_sysconf)
    assert params.memory_limit() == params.FALLBACK_MEMORY_LIMIT == 8 * 2**30


@pytest.mark.parametrize("value", [0, -4, 2.5, math.nan, math.inf, "3", True, None])
def test_whole_refuses_what_is_not_a_whole_number_in_range(value):
    with pytest.raises(ParameterError, match="max_pieces"):
        params.whole("max_pieces", value, 1)


@pytest.mark.parametrize("value", [3, 3.0, 10**6])
def test_whole_takes_whole_numbers(value):
    assert params.whole("pieces", value, 1) == int(value)


@pytest.mark.parametrize("value", [0, -5, math.nan, math.inf, "x", True])
def test_positive_refuses_zero_negative_and_non_finite(value):
    with pytest.raises(ParameterError, match="gap"):
        params.positive("gap", value)


def test_positive_may_allow_infinity():
    assert params.positive("time_limit", math.inf, allow_inf=True) == math.inf
    with pytest.raises(ParameterError):
        params.positive("time_limit", math.nan, allow_inf=True)


@pytest.mark.parametrize("name", ["bogus", "cuda:x", "", "CPU", None, "cpu "])
def test_device_names(name):
    with pytest.raises(ParameterError, match="device"):
        params.device(name)
    assert params.device("cpu") == "cpu"


def test_sizes_are_checked_against_memory_before_allocating(monkeypatch):
    monkeypatch.setattr(params, "memory_limit", lambda: 1 << 30)
    assert params.pieces(16, 133) == 16
    with pytest.raises(ParameterError, match=r"pieces 200000000 on 133 poses would need about .* GiB"):
        params.pieces(200_000_000, 133)
    with pytest.raises(ParameterError, match="batch"):
        params.batch(10**9, 5000)


# ------------------------------------------------------------------ input files


@contextlib.contextmanager
def _within(seconds: int = 20):
    """Fail (instead of hanging the suite) when the block is still running after ``seconds``:
    a reader blocked on a FIFO is interrupted by SIGALRM."""
    class Hung(BaseException):  # not an Exception: no reader's except clause swallows it
        pass

    def ring(signum, frame):
        raise Hung()

    old = signal.signal(signal.SIGALRM, ring)
    signal.alarm(seconds)
    try:
        yield
    except Hung:
        pytest.fail(f"still reading after {seconds} s: the reader blocks on a FIFO or a device")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def test_a_fifo_is_refused_before_it_is_opened_for_reading(tmp_path):
    fifo = tmp_path / "captures.npz"
    os.mkfifo(fifo)
    with _within():
        for check in (params.check_input_file, params.read_input_bytes, params.read_input_text):
            with pytest.raises(params.InputFileError, match=r"captures.npz: the file is not a regular "
                                                            r"file but a FIFO \(named pipe\)"):
                check(fifo)


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="no /dev/zero")
def test_a_device_and_a_link_to_it_are_refused(tmp_path):
    link = tmp_path / "result.json"
    link.symlink_to("/dev/zero")
    for path in ("/dev/zero", link):
        with pytest.raises(params.InputFileError, match="not a regular file but a character device"):
            params.read_input_bytes(path, "file", 2**40)


def test_a_folder_a_missing_file_and_the_size_cap(tmp_path):
    with pytest.raises(params.InputFileError, match="not a regular file but a directory"):
        params.read_input_bytes(tmp_path)
    with pytest.raises(params.InputFileError, match="no such file"):
        params.read_input_bytes(tmp_path / "nope")
    f = tmp_path / "run.toml"
    f.write_bytes(b"x" * 101)
    with pytest.raises(params.InputFileError, match="the run file is 101 bytes, over the limit of 100 bytes"):
        params.read_input_bytes(f, "run file", 100)
    assert params.read_input_bytes(f, "run file", 101) == b"x" * 101
    assert params.read_input_text(f) == "x" * 101
    f.write_bytes(b"\xff\xfe")
    with pytest.raises(params.InputFileError, match="not UTF-8 text"):
        params.read_input_text(f)
    # the caller's own error class and wording
    with pytest.raises(KeyError, match="the captures file is not a regular file"):
        params.read_input_bytes(tmp_path, "captures file", error=KeyError)


def test_nesting_depth_is_measured_without_recursion():
    assert params.bracket_depth("") == 0
    assert params.bracket_depth("[[{}], {}]") == 3
    assert params.bracket_depth("[" * 200_000 + "]" * 200_000) == 200_000
    deep = []
    for _ in range(100_000):
        deep = [deep]
    assert params.data_depth(deep) > params.MAX_NESTING
    assert params.data_depth({"a": [1, {"b": 2}]}) == 3
