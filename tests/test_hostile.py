"""Hostile inputs: every one ends with exit code 2 and ONE line on stderr, or the right result.

The corpus (``tests/corpus/build.py``) is generated once per session into a temporary
folder. The CLI is called in-process (``sensopt.cli.main``) except where a real process is
needed (a file-size limit, a memory probe, concurrent writers, the CI script).
"""
from __future__ import annotations

import contextlib
import io
import json
import multiprocessing
import os
import re
import shutil
import stat
import subprocess
import sys
import textwrap
import time
import traceback
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from corpus.build import build
from sensopt import cli
from sensopt.captures import CapturesError, read_captures
from test_cli import CONDITIONS, P, _study_from_cli_args, base

REPO = Path(__file__).resolve().parents[1]
CONTROL = re.compile(r"[\x00-\x1f\x7f]")


# ------------------------------------------------------------------ helpers


@pytest.fixture(scope="session")
def corpus(tmp_path_factory) -> dict:
    return build(tmp_path_factory.mktemp("corpus"))


def call(argv) -> tuple[int, str, str]:
    """Run the CLI in-process, capturing stdout and stderr ourselves (usable in any scope).

    An exception escaping ``main`` fails the test: the real command would print a Traceback.
    """
    out, err = io.StringIO(), io.StringIO()
    escaped = None
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = cli.main([str(a) for a in argv])
    except SystemExit as e:  # argparse: usage line + error line
        rc = e.code if isinstance(e.code, int) else 2
    except Exception as e:  # noqa: BLE001
        first = (str(e).strip().splitlines() or [""])[0][:200]
        where = next((f"{Path(f.filename).name}:{f.lineno}" for f in reversed(traceback.extract_tb(e.__traceback__))
                      if "sensopt" in f.filename or "solvers" in f.filename), "?")
        escaped = f"{type(e).__name__} at {where}: {first}"
    if escaped:  # outside the except block: no chained traceback in the report
        pytest.fail(f"sensopt.cli.main raised {escaped} (the command prints a Traceback); "
                    f"stderr so far: {err.getvalue()[-300:]!r}", pytrace=False)
    return rc, out.getvalue(), err.getvalue()


def assert_one_line(rc: int, out: str, err: str, *needles: str) -> str:
    """Exit 2, exactly one non-empty stderr line starting 'sensopt: error:', no control
    characters and no Traceback; every needle (case-insensitive) in that line."""
    assert rc == 2, f"exit {rc}, expected 2; stderr {err!r}; stdout tail {out[-300:]!r}"
    assert "Traceback" not in err, err
    lines = [line for line in err.split("\n") if line.strip()]
    assert len(lines) == 1, f"{len(lines)} stderr lines, expected one: {err!r}"
    line = lines[0]
    assert line.startswith("sensopt: error:"), line
    assert not CONTROL.search(line), f"raw control character in {line!r}"
    for n in needles:
        assert n.lower() in line.lower(), f"{n!r} not in {line!r}"
    return line


def refuses(argv, *needles) -> str:
    return assert_one_line(*call(argv), *needles)


def succeeds(argv) -> tuple[str, str]:
    """The command did its work: exit 0, or a verdict's code (1 violated, 3 inconclusive)."""
    rc, out, err = call(argv)
    assert rc in (0, 1, 3), f"exit {rc}; stderr {err!r}"
    return out, err


def args(corpus, command="certify", *extra, **swap) -> list:
    """test_cli.base on the corpus files, with e.g. captures=... or model=... swapped in."""
    files = {"model": corpus["model"], "captures": corpus["captures"], **swap}
    return base(files, command, *extra)


def stale_temporaries(folder: Path) -> list:
    return sorted(str(p) for p in Path(folder).rglob("*") if ".tmp" in p.name)


def snapshot(root: Path, skip: Path | None = None) -> dict:
    """path -> (size, mtime_ns, content) of every file under root, outside ``skip``."""
    snap = {}
    for p in sorted(Path(root).rglob("*")):
        if skip is not None and (p == skip or skip in p.parents):
            continue
        if p.is_file():
            st = p.stat()
            snap[str(p)] = (st.st_size, st.st_mtime_ns, p.read_bytes())
        else:
            snap[str(p)] = "dir"
    return snap


def is_root_writable(folder: Path) -> bool:
    probe = folder / ".probe"
    try:
        probe.write_text("x")
    except OSError:
        return False
    probe.unlink()
    return True


# ------------------------------------------------------------------ captures: names


HOSTILE_NAMES = ["caps_traversal", "caps_newline", "caps_ansi", "png_newline", "png_ansi"]


@pytest.mark.parametrize("key", HOSTILE_NAMES)
def test_hostile_condition_name_is_refused_on_read(corpus, key):
    with pytest.raises(CapturesError) as info:
        read_captures(corpus[key])
    msg = str(info.value)
    assert not CONTROL.search(msg), f"raw control character in {msg!r}"


@pytest.mark.parametrize("command", ["certify", "bounds"])
@pytest.mark.parametrize("key", HOSTILE_NAMES)
def test_hostile_condition_name_one_line_and_nothing_written_outside_out(
        corpus, tmp_path, monkeypatch, key, command):
    root = tmp_path / "root"
    outdir = root / "a" / "b" / "c" / "out"
    outdir.mkdir(parents=True)
    # where '../../../../tmp/x' (+ .json/.npz) lands when joined below the out folder, from
    # OUT.parts/ or from a created 'KEY-..' folder in it: tmp/ at every level above
    planted = [d / "tmp" / f"x{ext}" for d in (root, root / "a", root / "a" / "b", root / "a" / "b" / "c")
               for ext in ("", ".json", ".npz")]
    for p in planted:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text('{"planted": true}\n')
    global_targets = [Path("/tmp/x"), Path("/tmp/x.json"), Path("/tmp/x.npz")]
    existed = {p: p.exists() for p in global_targets}
    monkeypatch.chdir(outdir)
    before = snapshot(root, skip=outdir)
    out = outdir / ("r.json" if command == "certify" else "b.npz")
    rc, stdout, stderr = call(args(corpus, command, "--out", out, captures=corpus[key]))
    after = snapshot(root, skip=outdir)
    changed = sorted(set(before.items()) ^ set(after.items()))
    assert not changed, f"written outside the --out folder: {sorted({p for p, _ in changed})}"
    for p in global_targets:
        assert p.exists() == existed[p], f"{p} was written"
    line = assert_one_line(rc, stdout, stderr)
    assert Path(corpus[key]).name in line


# ------------------------------------------------------------------ captures: content


def test_huge_declared_array_one_line_without_allocating(corpus):
    tracemalloc.start()
    try:
        rc, out, err = call(args(corpus, "certify", captures=corpus["caps_huge"]))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert_one_line(rc, out, err, "caps_huge.npz")
    assert peak < 256 * 2**20, f"peak traced allocation {peak / 2**30:.2f} GiB"


@pytest.mark.parametrize("command", ["certify", "bounds"])
@pytest.mark.parametrize("key, needle", [
    ("caps_nan", "nan"),
    ("caps_range", "[0, 1]"),
    ("caps_shape", "shape"),
    ("caps_zero_poses", "poses"),
    ("caps_object", "object"),
])
def test_bad_frames_one_line(corpus, tmp_path, key, needle, command):
    out = tmp_path / ("r.json" if command == "certify" else "b.npz")
    refuses(args(corpus, command, "--out", out, captures=corpus[key]), Path(corpus[key]).name, needle)
    assert not out.exists()


# ------------------------------------------------------------------ checkpoints


CHECKPOINTS = ["ckpt_sparse", "ckpt_meta", "ckpt_int", "ckpt_nan", "ckpt_missing_key",
               "ckpt_wrong_shape", "ckpt_list", "ckpt_random", "ckpt_truncated",
               "ckpt_malicious", "ckpt_malicious_raw"]


@pytest.mark.parametrize("command", ["certify", "bounds"])
@pytest.mark.parametrize("key", CHECKPOINTS)
def test_bad_checkpoint_one_line(corpus, tmp_path, key, command):
    out = tmp_path / ("r.json" if command == "certify" else "b.npz")
    refuses(args(corpus, command, "--out", out, model=corpus[key]), Path(corpus[key]).name)
    assert not out.exists()
    assert not Path(corpus["malicious_marker"]).exists(), "the malicious pickle ran os.system"


def test_malicious_pickle_is_refused_by_the_loader_itself(corpus):
    from sensopt.network import NetworkError, load_state_dict_file

    for key in ("ckpt_malicious", "ckpt_malicious_raw"):
        with pytest.raises(NetworkError) as info:
            load_state_dict_file(corpus[key])
        assert "\n" not in str(info.value)
    assert not Path(corpus["malicious_marker"]).exists(), "the malicious pickle ran os.system"


# ------------------------------------------------------------------ parameters


def test_bounds_batch_minus_one_writes_nothing(corpus, tmp_path):
    out = tmp_path / "b.npz"
    refuses(args(corpus, "bounds", "--out", out, "--batch", "-1"), "batch")
    assert not out.exists() and not stale_temporaries(tmp_path)


def test_bounds_batch_zero_writes_nothing(corpus, tmp_path):
    out = tmp_path / "b.npz"
    refuses(args(corpus, "bounds", "--out", out, "--batch", "0"), "batch")
    assert not out.exists() and not stale_temporaries(tmp_path)


def test_certify_batch_minus_one(corpus, tmp_path):
    out = tmp_path / "r.json"
    refuses(args(corpus, "certify", "--out", out, "--batch", "-1"), "batch")
    assert not out.exists()


COMMON_BAD = [  # options both certify and bounds take
    (("--pieces", "0"), "pieces"),
    (("--pieces", "-3"), "pieces"),
    (("--stride", "0"), "stride"),
    (("--device", "bogus"), "bogus"),
    (("--conditions", ","), "condition"),
    (("--conditions", "nosuch"), "nosuch"),
]
CERTIFY_BAD = [
    (("--max-pieces", "0"), "pieces"),
    (("--max-pieces", "-4"), "pieces"),
    (("--time-limit", "nan"), "time"),
    (("--time-limit", "-5"), "time"),
    (("--gap", "inf"), "gap"),
    (("--gap", "nan"), "gap"),
    (("--gap", "0"), "gap"),
    (("--profiles", "segments:inf"), "segments"),
    (("--profiles", "segments:0"), "segments"),
    (("--profiles", "rate:-1"), "rate"),
    (("--profiles", "bogus"), "bogus"),
]


def _ids(rows):
    return [" ".join(extra) for extra, _ in rows]


@pytest.mark.parametrize("extra, needle", COMMON_BAD + CERTIFY_BAD, ids=_ids(COMMON_BAD + CERTIFY_BAD))
def test_certify_bad_parameter_one_line(corpus, tmp_path, extra, needle):
    out = tmp_path / "r.json"
    refuses(args(corpus, "certify", "--out", out, *extra), needle)
    assert not out.exists()


@pytest.mark.parametrize("extra, needle", COMMON_BAD, ids=_ids(COMMON_BAD))
def test_bounds_bad_parameter_one_line(corpus, tmp_path, extra, needle):
    out = tmp_path / "b.npz"
    refuses(args(corpus, "bounds", "--out", out, *extra), needle)
    assert not out.exists() and not stale_temporaries(tmp_path)


# A real process for what must not run in this one: a file-size limit (RLIMIT_FSIZE: writes
# fail half-way, as root too, unlike chmod) and an address-space limit with a traced peak
# (so a missing memory estimate cannot take the machine down). One process runs every job
# (torch is imported once) and prints one JSON line per finished job.
_PROBE = textwrap.dedent("""
    import contextlib, io, json, resource, signal, sys, tracemalloc
    import sensopt.cli, sensopt.certification, sensopt.bounds, sensopt.report, torch, numpy
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG
    for name, job in json.loads(sys.argv[1]).items():
        limit = getattr(resource, job["limit"])
        soft, hard = resource.getrlimit(limit)
        out, err = io.StringIO(), io.StringIO()
        tracemalloc.start()
        resource.setrlimit(limit, (job["value"], hard))
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    rc = sensopt.cli.main(job["argv"])
                except SystemExit as e:
                    rc = e.code
                except BaseException as e:
                    rc = f"raised {type(e).__name__}: {str(e)[:200]}"
        finally:
            resource.setrlimit(limit, (soft, hard))
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        print(json.dumps({"job": name, "rc": rc, "stdout": out.getvalue(), "stderr": err.getvalue(),
                          "peak": peak}), flush=True)
""")
PROBE_TIMEOUT = 120


@pytest.fixture(scope="module")
def probe(corpus, tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("probe")
    jobs, folders = {}, {}
    for command in ("certify", "bounds"):
        name = "r.json" if command == "certify" else "b.npz"
        folders[f"fsize-{command}"] = root / f"fsize-{command}"
        folders[f"fsize-{command}"].mkdir()
        out = folders[f"fsize-{command}"] / name
        jobs[f"fsize-{command}"] = {"limit": "RLIMIT_FSIZE", "value": 200, "out": str(out),
                                    "argv": [str(a) for a in args(corpus, command, "--out", out)]}
    for command in ("certify", "bounds"):
        name = "r.json" if command == "certify" else "b.npz"
        folders[f"pieces-{command}"] = root / f"pieces-{command}"
        folders[f"pieces-{command}"].mkdir()
        out = folders[f"pieces-{command}"] / name
        jobs[f"pieces-{command}"] = {"limit": "RLIMIT_AS", "value": 6 * 2**30, "out": str(out),
                                     "argv": [str(a) for a in args(corpus, command, "--out", out,
                                                                   "--pieces", "200000000")]}
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(jobs)], capture_output=True,
                              text=True, timeout=PROBE_TIMEOUT, cwd=root)
        stdout, stderr, note = proc.stdout, proc.stderr, f"exit {proc.returncode}"
    except subprocess.TimeoutExpired as e:
        stdout = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        stderr = e.stderr.decode() if isinstance(e.stderr, bytes) else (e.stderr or "")
        note = f"killed after {PROBE_TIMEOUT} s"
    done = {}
    for line in stdout.splitlines():
        if line.startswith('{"job"'):
            rec = json.loads(line)
            done[rec["job"]] = rec
    return {"done": done, "jobs": jobs, "folders": folders, "note": note, "stderr": stderr[-2000:]}


def _probed(probe, name) -> dict:
    rec = probe["done"].get(name)
    if rec is None:
        pytest.fail(f"job {name} did not finish in the probe process ({probe['note']}): "
                    f"{probe['stderr'][-500:]!r}", pytrace=False)
    if isinstance(rec["rc"], str):
        pytest.fail(f"sensopt.cli.main {rec['rc']} (the command prints a Traceback)", pytrace=False)
    return rec


@pytest.mark.parametrize("command", ["certify", "bounds"])
def test_huge_pieces_refused_by_a_memory_estimate(probe, command):
    """--pieces 200000000 on 3 poses: refused by an estimate, before allocating."""
    rec = _probed(probe, f"pieces-{command}")
    assert_one_line(rec["rc"], rec["stdout"], rec["stderr"], "pieces")
    assert rec["peak"] < 256 * 2**20, f"allocated {rec['peak'] / 2**30:.2f} GiB before refusing"
    assert not Path(probe["jobs"][f"pieces-{command}"]["out"]).exists()


# ------------------------------------------------------------------ result files


@pytest.fixture(scope="module")
def result(corpus, tmp_path_factory) -> dict:
    """An uninterrupted tiny certify (r.json) and the parts folder an interrupted one leaves."""
    d = tmp_path_factory.mktemp("result")
    out = d / "r.json"
    argv = [a for a in args(corpus, "certify", "--out", out) if a != "--quiet"]
    succeeds(argv)
    parts = d / "parts-template"
    _study_from_cli_args([str(a) for a in argv], parts)
    assert len(list(parts.glob("*.json"))) == 1 + len(CONDITIONS)
    return {"json": out, "payload": json.loads(out.read_text()), "parts": parts, "argv": argv}


def _sensitivity_argv(command, source, *extra):
    more = {"window": ["--tolerance-models", "linear"], "sweep": ["--grid", "t_cl=0.5:3:5"], "whatif": []}
    return [command, str(source), *more[command], "--quiet", *extra]


def _edited(result, tmp_path, edit, name="edited.json") -> Path:
    d = json.loads(json.dumps(result["payload"]))
    edit(d)
    p = tmp_path / name
    p.write_text(json.dumps(d, indent=1))
    return p


def _target_case(d) -> dict:
    """The first non-vacuous case (not certified on the tiny student)."""
    return next(c for c in d["cases"] if not c["vacuous"])


def edit_verdict(d):
    c = _target_case(d)
    new = "certified" if c["verdict"] != "certified" else "violated"
    c["verdict"] = new
    c["classes"]["triangle"]["verdict"] = new


def edit_bound(d):
    """A coherent edit: the certified lower bound moved outward (still holds the exhibited)."""
    k = _target_case(d)["classes"]["triangle"]
    k["certified"] = [k["certified"][0] - 0.25 * d["tol"], k["certified"][1]]
    k["certified_rel"] = [v / d["tol"] for v in k["certified"]]


@pytest.mark.parametrize("command", ["window", "sweep", "whatif"])
def test_unedited_result_is_accepted(result, command):
    succeeds(_sensitivity_argv(command, result["json"]))


def test_sweep_unknown_model(result):
    refuses(["sweep", result["json"], "--grid", "t_cl=0.5:3:5", "--tolerance-model", "bogus", "--quiet"], "bogus")


def test_sweep_repeated_grid_parameter(result):
    refuses(["sweep", result["json"], "--grid", "t_cl=0.5:3:5", "--grid", "t_cl=1:2:3", "--quiet"], "t_cl")


def test_sweep_csv_into_a_directory(result, tmp_path):
    (tmp_path / "already").mkdir()
    refuses(["sweep", result["json"], "--grid", "t_cl=0.5:3:5", "--csv", tmp_path / "already", "--quiet"],
            "already")


@pytest.mark.parametrize("edit", [edit_verdict, edit_bound], ids=["verdict", "bound"])
@pytest.mark.parametrize("command", ["window", "sweep", "whatif"])
def test_edited_result_is_refused(result, tmp_path, command, edit):
    src = _edited(result, tmp_path, edit)
    line = refuses(_sensitivity_argv(command, src))
    assert re.search(r"edited|digest", line, re.I), line


@pytest.mark.parametrize("edit", [edit_verdict, edit_bound], ids=["verdict", "bound"])
@pytest.mark.parametrize("command", ["window", "sweep", "whatif"])
def test_edited_result_runs_with_trust_edited(result, tmp_path, command, edit):
    src = _edited(result, tmp_path, edit)
    succeeds(_sensitivity_argv(command, src, "--trust-edited"))


def _tolerance_edit(field, value):
    def edit(d):
        d["provenance"]["parameters"]["tolerance_inputs"][field] = value
    return edit


BAD_TOLERANCE = [("speed", -3.0), ("t_cl", 0.0), ("speed", "fast"), ("lane_width", "3.5")]


@pytest.mark.parametrize("trust", [False, True], ids=["plain", "trust-edited"])
@pytest.mark.parametrize("field, value", BAD_TOLERANCE, ids=[f"{f}={v!r}" for f, v in BAD_TOLERANCE])
@pytest.mark.parametrize("command", ["window", "sweep", "whatif"])
def test_invalid_tolerance_inputs_in_provenance(result, tmp_path, command, field, value, trust):
    src = _edited(result, tmp_path, _tolerance_edit(field, value))
    if trust:  # past the digest check, the field itself must be named
        refuses(_sensitivity_argv(command, src, "--trust-edited"), field)
    else:
        refuses(_sensitivity_argv(command, src))


# ------------------------------------------------------------------ resume from damaged parts


def _damage_verdict(path: Path):
    d = json.loads(path.read_text())
    new = "certified" if d["verdict"] != "certified" else "violated"
    d["verdict"] = new
    d["classes"]["triangle"]["verdict"] = new
    path.write_text(json.dumps(d))


DAMAGE = {
    "list": lambda p: p.write_text("[]"),
    "empty-object": lambda p: p.write_text("{}"),
    "null": lambda p: p.write_text("null"),
    "garbage": lambda p: p.write_bytes(b"\x00\xff\xfe garbage \x89PNG\r\n\x1a\n" * 8),
    "edited-verdict": _damage_verdict,
}


def _summary(payload) -> dict:
    return {c["condition"]: (c["verdict"], {name: (k["verdict"], k["certified"])
                                            for name, k in c["classes"].items()})
            for c in payload["cases"]}


def _part_of(parts: Path, condition: str) -> Path:
    """The part file holding ``condition`` (found by content, whatever its file name)."""
    found = []
    for p in parts.glob("*.json"):
        try:
            d = json.loads(p.read_text())
        except ValueError:
            continue
        if isinstance(d, dict) and (d.get("condition") == condition
                                    or (d.get("case") or {}).get("condition") == condition):
            found.append(p)
    assert len(found) == 1, (condition, sorted(p.name for p in parts.iterdir()))
    return found[0]


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_part_is_recomputed(result, tmp_path, caplog, damage):
    """A damaged part is recomputed and the run says so (on stderr; a logging warning, which
    reaches stderr in a real process, counts too), and the result equals an uninterrupted run."""
    out = tmp_path / "r.json"
    parts = out.with_name(out.name + ".parts")
    shutil.copytree(result["parts"], parts)
    DAMAGE[damage](_part_of(parts, "fog"))
    argv = list(result["argv"])
    argv[argv.index("--out") + 1] = str(out)
    caplog.set_level("WARNING")
    _, err = succeeds(argv)
    said = err.splitlines() + [r.getMessage() for r in caplog.records if r.levelno >= 30]
    assert any("fog" in line and "recomput" in line.lower() for line in said), said
    assert _summary(json.loads(out.read_text())) == _summary(result["payload"])


# ------------------------------------------------------------------ writes


def _reason(line: str, *reasons: str):
    assert any(r.lower() in line.lower() for r in reasons), f"no reason among {reasons} in {line!r}"


@pytest.mark.parametrize("command", ["certify", "bounds"])
def test_out_parent_is_a_regular_file(corpus, tmp_path, command):
    blocker = tmp_path / "blocker"
    blocker.write_text("a regular file\n")
    out = blocker / ("r.json" if command == "certify" else "b.npz")
    line = refuses(args(corpus, command, "--out", out))
    assert str(blocker) in line, line
    _reason(line, "not a directory", "file exists", "is a file", "is a regular file")
    assert blocker.read_text() == "a regular file\n"
    assert not stale_temporaries(tmp_path), stale_temporaries(tmp_path)


@pytest.mark.parametrize("command", ["certify", "bounds"])
def test_out_in_a_read_only_directory(corpus, tmp_path, command):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if is_root_writable(ro):
            pytest.skip("running as root: permissions do not stop writes (see the RLIMIT_FSIZE test)")
        out = ro / ("r.json" if command == "certify" else "b.npz")
        line = refuses(args(corpus, command, "--out", out))
        assert str(ro) in line, line
        _reason(line, "permission denied", "read-only")
        assert not stale_temporaries(ro) and not out.exists()
    finally:
        ro.chmod(stat.S_IRWXU)


@pytest.mark.parametrize("command", ["certify", "bounds"])
def test_out_write_fails_file_too_large(probe, command):
    """A write that fails half-way (RLIMIT_FSIZE of 200 bytes, in the probe process)."""
    rec = _probed(probe, f"fsize-{command}")
    out = Path(probe["jobs"][f"fsize-{command}"]["out"])
    line = assert_one_line(rec["rc"], rec["stdout"], rec["stderr"], out.name)
    _reason(line, "file too large", "too large")
    folder = probe["folders"][f"fsize-{command}"]
    assert not stale_temporaries(folder), stale_temporaries(folder)


def test_bounds_keeps_the_result_when_the_write_fails(corpus, tmp_path, monkeypatch):
    """The target passes the up-front check but the write fails once the bounds are
    computed (a full disk): the result is saved to a fallback the one line names."""
    import tempfile

    import sensopt.storage as storage

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "fallback"))
    (tmp_path / "fallback").mkdir()
    out = tmp_path / "b.npz"
    real = storage.write_npz

    def full_disk(path, *a, **k):
        if Path(path) == out:
            raise storage.OutputError(f"cannot write {path}: No space left on device")
        return real(path, *a, **k)

    monkeypatch.setattr(storage, "write_npz", full_disk)
    line = refuses(args(corpus, "bounds", "--out", out))
    assert str(out) in line and "No space left" in line, line
    tokens = [re.sub(r"[)\],;:.'\"]+$", "", t) for t in re.findall(r"[^\s'\"()\[]+", line)]
    saved = [Path(t) for t in tokens if t and Path(t).is_file() and Path(t) != out]
    assert saved and saved[0].parent == tmp_path / "fallback", f"no existing fallback file named in {line!r}"
    with np.load(saved[0], allow_pickle=False) as z:
        for name in CONDITIONS:
            assert z[f"{name}/lo"].shape == (P, 3)


def _writer(path: str, k: int, n: int) -> list:
    from sensopt.report import write_json

    errors = []
    for i in range(n):
        try:
            write_json(path, {"writer": k, "i": i, "data": list(range(3000))})
        except Exception as e:  # noqa: BLE001
            errors.append(f"writer {k} write {i}: {type(e).__name__}: {e}")
    return errors


def test_concurrent_writers_and_a_reader(tmp_path):
    path = tmp_path / "shared" / "r.json"
    path.parent.mkdir()
    # fork: the writers need nothing re-imported (spawn would import torch four times over)
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    with ctx.Pool(4) as pool:
        jobs = pool.starmap_async(_writer, [(str(path), k, 50) for k in range(4)])
        reads, bad, seen = 0, [], False
        deadline = time.monotonic() + 120
        while not jobs.ready() and time.monotonic() < deadline:
            try:
                text = path.read_text()
            except FileNotFoundError:
                if seen:
                    bad.append("FileNotFoundError after the first write")
                continue
            seen = True
            reads += 1
            try:
                d = json.loads(text)
                assert d["data"][-1] == 2999
            except (ValueError, KeyError, AssertionError) as e:
                bad.append(f"{type(e).__name__}: {e} ({len(text)} chars)")
        assert jobs.ready(), "writers did not finish within 120 s"
        errors = [e for per in jobs.get() for e in per]
    assert not errors, f"{len(errors)} writer errors, e.g. {errors[:3]}"
    assert not bad, f"{len(bad)} of {reads} reads invalid, e.g. {bad[:3]}"
    assert json.loads(path.read_text())["i"] == 49
    assert not stale_temporaries(path.parent), stale_temporaries(path.parent)


# ------------------------------------------------------------------ windowed witnesses


@pytest.mark.parametrize("captures", ["captures", "captures_window"])
def test_windowed_witnesses_belong_to_the_base_class(corpus, tmp_path, captures):
    """captures: the tiny case; captures_window: 5 poses where the worst window's witness,
    left as the solver returns it, is not one strength outside the window."""
    out = tmp_path / "w.json"
    succeeds(args(corpus, "certify", "--profiles", "square,triangle", "--window", "1", "--out", out,
                  captures=corpus[captures]))
    payload = json.loads(out.read_text())
    for case in payload["cases"]:
        classes = case["classes"]
        assert "square@window1" in classes and "triangle@window1" in classes, list(classes)
        for side in ("witness_lo", "witness_hi"):
            sq = classes["square@window1"][side]
            assert len(sq) == case["poses"], (case["condition"], side, sq)
            assert len(set(sq)) == 1, f"{case['condition']} square@window1 {side} is not one strength: {sq}"
            assert 0.0 <= sq[0] <= 1.0
            tri = classes["triangle@window1"][side]
            assert len(tri) == case["poses"] and all(0.0 <= s <= 1.0 for s in tri), tri


# ------------------------------------------------------------------ CI


def _fake_python(tmp_path: Path, pytest_rc: int) -> dict:
    bindir = tmp_path / f"bin{pytest_rc}"
    bindir.mkdir()
    log = tmp_path / f"calls{pytest_rc}.log"
    fake = bindir / "python3"
    fake.write_text(textwrap.dedent(f"""\
        #!/bin/sh
        echo "$*" >> '{log}'
        if [ "$1" = "-m" ] && [ "$2" = "pytest" ]; then exit {pytest_rc}; fi
        exit 0
    """))
    fake.chmod(0o755)
    env = {**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ.get('PATH', '/usr/bin:/bin')}"}
    return {"env": env, "log": log}


def _ci(tmp_path, pytest_rc):
    fake = _fake_python(tmp_path, pytest_rc)
    proc = subprocess.run(["bash", str(REPO / ".ci" / "run")], capture_output=True, text=True,
                          env=fake["env"], timeout=60)
    calls = fake["log"].read_text().splitlines() if fake["log"].exists() else []
    assert any(c.startswith("-m pytest") for c in calls), f"the fake python3 was not used: {calls}"
    return proc


@pytest.mark.parametrize("pytest_rc", [0, 1])
def test_ci_passes_pytest_exit_codes_through(tmp_path, pytest_rc):
    assert _ci(tmp_path, pytest_rc).returncode == pytest_rc


def test_ci_fails_when_no_test_is_collected(tmp_path):
    proc = _ci(tmp_path, 5)
    assert proc.returncode != 0, f"exit 0 although pytest collected nothing: {proc.stdout!r}"
    assert (proc.stdout + proc.stderr).strip(), "no message"


# ------------------------------------------------------------------ sizes and values where they enter


TOLERANCE_EXTREMES = [("--t-cl", "1e-200"), ("--t-cl", "1e200"), ("--speed", "1e-200"), ("--speed", "1e200"),
                      ("--delta-max-deg", "1e-300"), ("--wheelbase", "1e300")]


@pytest.mark.parametrize("flag, value", TOLERANCE_EXTREMES, ids=[f"{f}={v}" for f, v in TOLERANCE_EXTREMES])
def test_certify_tolerance_input_outside_its_physical_range(corpus, tmp_path, flag, value):
    """1e-200 s divided by zero and 1e200 s overflowed: the range is checked where it enters."""
    out = tmp_path / "r.json"
    refuses(args(corpus, "certify", "--out", out, flag, value), flag.lstrip("-").replace("-", "_"), "must be")
    assert not out.exists()


@pytest.mark.parametrize("flag, value", TOLERANCE_EXTREMES, ids=[f"{f}={v}" for f, v in TOLERANCE_EXTREMES])
@pytest.mark.parametrize("command", ["window", "sweep", "whatif"])
def test_sensitivity_tolerance_input_outside_its_physical_range(result, command, flag, value):
    """whatif --t-cl 1e-200 used to give tol = inf and call every case certified."""
    refuses(_sensitivity_argv(command, result["json"], flag, value), flag.lstrip("-").replace("-", "_"))


@pytest.mark.parametrize("grid, needle", [
    ("t_cl=1e-200:1:3", "t_cl"), ("speed=5,1e200", "speed"), ("t_cl=0:3:5", "t_cl"),
])
def test_sweep_grid_outside_the_ranges(result, grid, needle):
    """(A grid over the point cap is the probe's "sweep" job: it would allocate on a regression.)"""
    refuses(["sweep", result["json"], "--grid", grid, "--quiet"], needle)


@pytest.mark.parametrize("spec, needle", [(",,,", "no profile class"), (" , ", "no profile class"),
                                          ("rate:5", "rate"), ("segments:1e300", "segments")])
def test_profile_lists_that_name_nothing_or_out_of_range(corpus, tmp_path, spec, needle):
    """--profiles ,,, used to fall back to the defaults in silence."""
    refuses(args(corpus, "certify", "--out", tmp_path / "r.json", "--profiles", spec), needle)


@pytest.fixture(scope="module")
def sized(corpus, tmp_path_factory) -> dict:
    """Files whose sizes and values are hostile, next to the corpus' valid inputs."""
    from sensopt.captures import captures_from_arrays, write_captures

    d = tmp_path_factory.mktemp("sized")
    out = {"dir": d}
    good = read_captures(corpus["captures"])
    out["stations"] = write_captures(d / "stations.npz", captures_from_arrays(
        good.clear, dict(good.conditions), station=np.arange(good.P) * 5e-324))
    deep_toml = d / "deep.toml"
    deep_toml.write_text("[certify]\nprofiles = " + "[" * 5000 + "]" * 5000 + "\n")
    out["deep_toml"] = deep_toml
    dotted = d / "dotted.toml"
    dotted.write_text("[certify]\n" + ".".join(["x"] * 5000) + " = 1\n")
    out["dotted_toml"] = dotted
    arch = d / "deep-arch.toml"
    arch.write_text("[student]\nchannels = " + "[" * 5000 + "]" * 5000 + "\n")
    out["deep_arch"] = arch
    deep_json = d / "deep.json"
    deep_json.write_text("[" * 100_000 + "]" * 100_000)
    out["deep_json"] = deep_json
    return out


def test_station_spacing_of_5e_324_is_one_line(corpus, sized, tmp_path):
    """ceil(speed x T_cl / 5e-324) overflowed; the window's auto poses name the captures."""
    refuses(args(corpus, "certify", "--out", tmp_path / "r.json", captures=sized["stations"]),
            "stations.npz", "spacing")


@pytest.mark.parametrize("argv, key", [
    (lambda c, s: args(c, "certify", "--config", s["deep_toml"]), "deep_toml"),
    (lambda c, s: args(c, "certify", "--config", s["dotted_toml"]), "dotted_toml"),
    (lambda c, s: ["certify", "--model", c["model"], "--arch", s["deep_arch"], "--captures", c["captures"],
                   "--quiet"], "deep_arch"),
    (lambda c, s: args(c, "certify", "--closed-loop", s["deep_json"]), "deep_json"),
    (lambda c, s: ["show", s["deep_json"]], "deep_json"),
    (lambda c, s: ["whatif", s["deep_json"], "--quiet"], "deep_json"),
], ids=["config", "config-dotted-keys", "arch", "closed-loop", "show", "whatif"])
def test_deeply_nested_toml_and_json_are_one_line(corpus, sized, argv, key):
    """TOML nested 5,000 deep and JSON 100,000 deep ended in RecursionError."""
    refuses(argv(corpus, sized), Path(sized[key]).name, "nested")


# A real process for readers that could hang or eat the memory on a regression: every job
# runs under an address-space limit (as _PROBE's) and an alarm, and prints one JSON line.
_INPUT_PROBE = textwrap.dedent("""
    import contextlib, io, json, resource, signal, sys, tracemalloc
    import sensopt.cli, sensopt.certification, sensopt.bounds, sensopt.report, torch, numpy
    try:
        import onnxruntime  # noqa: F401  (mapped before the limit)
    except ImportError:
        pass

    class Hung(BaseException):
        pass

    def ring(signum, frame):
        raise Hung()

    signal.signal(signal.SIGALRM, ring)
    for name, job in json.loads(sys.argv[1]).items():
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        out, err = io.StringIO(), io.StringIO()
        tracemalloc.start()
        resource.setrlimit(resource.RLIMIT_AS, (job["as"], hard))
        signal.alarm(job["alarm"])
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    rc = sensopt.cli.main(job["argv"])
                except SystemExit as e:
                    rc = e.code
                except Hung:
                    rc = f"still running after {job['alarm']} s (blocked on a FIFO or a device?)"
                except BaseException as e:
                    rc = f"raised {type(e).__name__}: {str(e)[:200]}"
        finally:
            signal.alarm(0)
            resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        print(json.dumps({"job": name, "rc": rc, "stdout": out.getvalue(), "stderr": err.getvalue(),
                          "peak": peak}), flush=True)
""")


def _onnx_declaring(path: Path, shape) -> Path:
    """A valid ONNX chain on an input declared ``shape``: a scale, an average pool over the
    whole frame, a Gemm to one output (a few bytes; the declared sample is what is huge)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    c, h, w = shape[1:]
    nodes = [helper.make_node("Mul", ["x", "k"], ["a"]),
             helper.make_node("AveragePool", ["a"], ["p"], kernel_shape=[h, w]),
             helper.make_node("Flatten", ["p"], ["f"]),
             helper.make_node("Gemm", ["f", "G"], ["y"], transB=1)]
    inits = {"k": np.array(0.5, np.float32), "G": np.ones((1, c), np.float32)}
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, list(shape))],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [shape[0], 1])],
                              initializer=[numpy_helper.from_array(v, k) for k, v in inits.items()])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), str(path))
    return path


@pytest.fixture(scope="module")
def input_probe(corpus, result, tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("input-probe")
    named = {}
    for name in ("captures.npz", "run.toml", "arch.toml", "result.json", "loop.json", "models.toml"):
        named[name] = root / f"fifo-{name}"
        os.mkfifo(named[name])
    zero = root / "zero.toml"  # a link to /dev/zero with the name a TOML reader expects
    zero.symlink_to("/dev/zero")
    big = root / "big.toml"
    big.write_text("size = [40000, 40000]\n")
    cases = root / "cases.csv"
    cases.write_text("case,lo,hi\na,-0.001,0.002\n")
    syn = root / "syn.toml"
    syn.write_text((REPO / "studies" / "synthetic.toml").read_text().replace("poses = 60", "poses = 1000000000000"))
    payload = json.loads(json.dumps(result["payload"]))
    payload["provenance"]["parameters"]["pieces"] = 10**10
    r10 = root / "r10.json"
    r10.write_text(json.dumps(payload))
    import importlib.util

    has_onnx = importlib.util.find_spec("onnx") is not None
    base_args = [str(a) for a in args(corpus, "certify")]
    jobs = {
        # sizes: refused before allocating (or, for segments:K, solved as min(K, poses))
        "segments": args(corpus, "certify", "--profiles", "segments:100000000"),
        "sweep": ["sweep", cases, "--grid", "t_cl=0.5:3:4000000000", "--quiet"],
        "preprocess": args(corpus, "certify", "--preprocess", big),
        "synthetic": ["demo", "--study", syn, "--quiet"],
        "export": ["export", r10, "--case", "fog", "--pose", "0", "--piece", "0", "--to",
                   root / "export", "--trust-edited"],
        # special files: refused before reading
        "captures-fifo": args(corpus, "certify", captures=named["captures.npz"]),
        "captures-zero": args(corpus, "certify", captures="/dev/zero"),
        "config-fifo": base_args + ["--config", named["run.toml"]],
        "config-zero": base_args + ["--config", zero],
        "arch-fifo": ["certify", "--model", corpus["model"], "--arch", named["arch.toml"], "--captures",
                      corpus["captures"], "--quiet"],
        "arch-zero": ["certify", "--model", corpus["model"], "--arch", zero, "--captures", corpus["captures"],
                      "--quiet"],
        "preprocess-zero": args(corpus, "certify", "--preprocess", zero),
        "closed-loop-fifo": base_args + ["--closed-loop", named["loop.json"]],
        "study-fifo": ["certify", "--study", named["models.toml"], "--quiet"],
        "show-fifo": ["show", named["result.json"]],
        "show-zero": ["show", "/dev/zero"],
        "whatif-zero": ["whatif", "/dev/zero", "--quiet"],
    }
    if has_onnx:
        wide = _onnx_declaring(root / "wide.onnx", (1, 3, 100_000, 100_000))
        jobs["onnx-shape"] = ["certify", "--model", wide, "--captures", corpus["captures"], "--quiet"]
    jobs = {k: {"argv": [str(a) for a in v], "as": 6 * 2**30, "alarm": 20} for k, v in jobs.items()}
    try:
        proc = subprocess.run([sys.executable, "-c", _INPUT_PROBE, json.dumps(jobs)], capture_output=True,
                              text=True, timeout=PROBE_TIMEOUT + 20 * len(jobs) // 4, cwd=root)
        stdout, stderr, note = proc.stdout, proc.stderr, f"exit {proc.returncode}"
    except subprocess.TimeoutExpired as e:
        stdout = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        stderr = e.stderr.decode() if isinstance(e.stderr, bytes) else (e.stderr or "")
        note = "killed by the timeout"
    done = {}
    for line in stdout.splitlines():
        if line.startswith('{"job"'):
            rec = json.loads(line)
            done[rec["job"]] = rec
    return {"done": done, "jobs": jobs, "note": note, "stderr": stderr[-2000:], "named": named}


SIZE_JOBS = [("sweep", ["4000000000", "points"]), ("preprocess", ["captures.npz", "40000x40000", "GiB"]),
             ("synthetic", ["syn.toml", "poses", "GiB"]), ("onnx-shape", ["wide.onnx", "100000", "GiB"]),
             ("export", ["r10.json", "pieces", "GiB"])]


@pytest.mark.parametrize("job, needles", SIZE_JOBS, ids=[j for j, _ in SIZE_JOBS])
def test_sizes_are_refused_by_the_memory_rule_before_allocating(input_probe, job, needles):
    """A sweep of 4e9 points, a preprocess size of 40000^2, a synthetic study of 1e12 poses,
    an ONNX input declared (1, 3, 1e5, 1e5), a result of 1e10 pieces given to export."""
    if job not in input_probe["jobs"]:
        pytest.skip("needs the onnx package")
    rec = _probed(input_probe, job)
    assert_one_line(rec["rc"], rec["stdout"], rec["stderr"], *needles)
    assert rec["peak"] < 256 * 2**20, f"allocated {rec['peak'] / 2**30:.2f} GiB before refusing"


def test_segments_beyond_the_poses_is_the_triangle_class_without_its_table(input_probe):
    """--profiles segments:100000000 on 3 poses: at least as many runs as poses bounds nothing,
    so it is solved as the triangle class (its (P, K, candidates) table was 24 GiB)."""
    rec = _probed(input_probe, "segments")
    assert rec["rc"] == 0, rec["stderr"][-500:]
    assert rec["peak"] < 256 * 2**20, f"allocated {rec['peak'] / 2**30:.2f} GiB"


SPECIAL_JOBS = [
    ("captures-fifo", "fifo-captures.npz", "FIFO"), ("captures-zero", "/dev/zero", "character device"),
    ("config-fifo", "fifo-run.toml", "FIFO"), ("config-zero", "zero.toml", "character device"),
    ("arch-fifo", "fifo-arch.toml", "FIFO"), ("arch-zero", "zero.toml", "character device"),
    ("preprocess-zero", "zero.toml", "character device"), ("closed-loop-fifo", "fifo-loop.json", "FIFO"),
    ("study-fifo", "fifo-models.toml", "FIFO"), ("show-fifo", "fifo-result.json", "FIFO"),
    ("show-zero", "/dev/zero", "character device"), ("whatif-zero", "/dev/zero", "character device"),
]


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="no /dev/zero")
@pytest.mark.parametrize("job, name, kind", SPECIAL_JOBS, ids=[j for j, _, _ in SPECIAL_JOBS])
def test_special_files_as_inputs_are_refused_before_reading(input_probe, job, name, kind):
    """/dev/zero was read until MemoryError and a FIFO hung: every input must be a regular file."""
    rec = _probed(input_probe, job)
    assert_one_line(rec["rc"], rec["stdout"], rec["stderr"], name, "not a regular file", kind)


@pytest.mark.parametrize("extra, needle", [(("--max-pieces", "100000000000"), "max_pieces"),
                                           (("--workers", "1000000", "--scheduler", "local"), "workers")],
                         ids=["max-pieces", "workers"])
def test_budgets_and_process_counts_are_checked_by_the_memory_rule(corpus, tmp_path, extra, needle):
    """--max-pieces 1e11 let branch and bound grow a case past the memory; --scheduler local
    --workers 1e6 started a million worker processes."""
    if "--scheduler" in extra:
        pytest.importorskip("distributed")
    import sensopt.cluster

    def never(*a, **k):
        raise AssertionError("a cluster was started")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sensopt.cluster, "dask_client", never)
        refuses(args(corpus, "certify", "--out", tmp_path / "r.json", *extra), needle, "GiB")
