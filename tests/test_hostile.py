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
from helpers import CLI_ARCH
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
    """A coherent edit: the certified lower bound moved outward (still holds the exhibited),
    with the fields derived from it (gap, the relative columns)."""
    k = _target_case(d)["classes"]["triangle"]
    k["certified"] = [k["certified"][0] - 0.25 * d["tol"], k["certified"][1]]
    k["certified_rel"] = [v / d["tol"] for v in k["certified"]]
    (lo, hi), (elo, ehi) = k["certified"], k["exhibited"]
    k["gap"] = max(hi - ehi, elo - lo)
    k["gap_rel"] = k["gap"] / d["tol"]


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


@pytest.mark.parametrize("command", ["window", "sweep", "whatif"])
def test_edited_result_runs_with_trust_edited(result, tmp_path, command):
    src = _edited(result, tmp_path, edit_bound)  # coherent: it agrees with itself
    succeeds(_sensitivity_argv(command, src, "--trust-edited"))


@pytest.mark.parametrize("command", ["window", "sweep", "whatif"])
def test_trust_edited_never_takes_a_verdict_its_bounds_do_not_give(result, tmp_path, command):
    src = _edited(result, tmp_path, edit_verdict)
    refuses(_sensitivity_argv(command, src, "--trust-edited"), "class 'triangle': verdict")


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

    import sensopt.core.storage as storage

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


# ------------------------------------------------------------------ outputs never replace inputs


def _own_inputs(corpus, tmp_path) -> dict:
    """Copies of the corpus model and captures (a failing test must not damage the corpus)."""
    files = {k: tmp_path / Path(corpus[k]).name for k in ("model", "captures")}
    for k, p in files.items():
        shutil.copyfile(corpus[k], p)
    return files


def _no_work(monkeypatch):
    import sensopt.cli.certify as cc

    def never(*a, **k):
        raise AssertionError("the inputs were loaded before the outputs were checked")

    monkeypatch.setattr(cc, "_load_inputs", never)


@pytest.mark.parametrize("command, flag, which", [
    ("certify", "--out", "model"), ("certify", "--out", "captures"), ("bounds", "--out", "captures"),
    ("bounds", "--out", "model"), ("certify", "--csv", "model"), ("certify", "--out", "link-to-model"),
    ("certify", "--out", "config"),
])
def test_an_output_that_is_an_input_is_refused_before_any_work(corpus, tmp_path, monkeypatch, command, flag,
                                                                which):
    """certify --out model.pt replaced the checkpoint, bounds --out captures.npz the captures."""
    files = _own_inputs(corpus, tmp_path)
    files["config"] = tmp_path / "run.toml"
    files["config"].write_text("[certify]\npieces = 3\n")
    target = files.get(which)
    if which == "link-to-model":
        target = tmp_path / "r.json"
        target.symlink_to(files["model"])
    before = {k: p.read_bytes() for k, p in files.items()}
    _no_work(monkeypatch)
    extra = ["--config", files["config"]] if which == "config" else []
    line = refuses(args(corpus, command, flag, target, *extra, **{k: files[k] for k in ("model", "captures")}),
                   flag, "same file")
    assert "input" in line, line
    assert {k: p.read_bytes() for k, p in files.items()} == before


def test_csv_equal_to_out_is_refused(corpus, tmp_path, monkeypatch):
    _no_work(monkeypatch)
    out = tmp_path / "r.json"
    refuses(args(corpus, "certify", "--out", out, "--csv", out), "--csv", "--out")
    assert not out.exists()


@pytest.mark.parametrize("command", ["window", "sweep", "whatif"])
def test_sensitivity_out_equal_to_its_source_is_refused(result, tmp_path, command):
    src = tmp_path / "r.json"
    shutil.copyfile(result["json"], src)
    before = src.read_bytes()
    refuses(_sensitivity_argv(command, src, "--out", src), "--out", "source")
    assert src.read_bytes() == before
    if command == "sweep":
        refuses(_sensitivity_argv(command, src, "--csv", src), "--csv", "source")
        assert src.read_bytes() == before


def _special(tmp_path: Path, kind: str, request) -> Path:
    if kind == "/dev/null":
        return Path(os.devnull)
    if kind == "fifo":
        os.mkfifo(tmp_path / "fifo")
        return tmp_path / "fifo"
    if kind == "link-to-/dev/null":
        (tmp_path / "null").symlink_to(os.devnull)
        return tmp_path / "null"
    if kind == "socket":
        import socket
        import tempfile

        folder = Path(tempfile.mkdtemp(dir="/tmp" if Path("/tmp").is_dir() else None))  # a short path
        request.addfinalizer(lambda: shutil.rmtree(folder, ignore_errors=True))
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(folder / "s"))
        s.close()
        return folder / "s"
    raise ValueError(kind)


@pytest.mark.parametrize("kind", ["/dev/null", "fifo", "link-to-/dev/null", "socket"])
@pytest.mark.parametrize("command", ["certify", "bounds"])
def test_an_output_that_is_a_special_file_is_refused(corpus, tmp_path, monkeypatch, request, command, kind):
    """--out on a device or a FIFO replaced the node with a regular file and exited 0."""
    if kind == "socket" and not hasattr(__import__("socket"), "AF_UNIX"):
        pytest.skip("no Unix sockets here")
    target = _special(tmp_path, kind, request)
    mode = os.stat(target).st_mode
    _no_work(monkeypatch)
    line = refuses(args(corpus, command, "--out", target), str(target), "regular file")
    _reason(line, "character device", "fifo", "socket")
    assert os.stat(target).st_mode == mode  # the node is still there, as it was


def _parts_folder(result, tmp_path) -> tuple[Path, list]:
    out = tmp_path / "r.json"
    argv = list(result["argv"])
    argv[argv.index("--out") + 1] = str(out)
    return out, argv


def test_a_finished_run_keeps_a_file_of_the_users_in_its_parts_folder(result, tmp_path):
    """The parts folder was deleted with everything in it (shutil.rmtree)."""
    out, argv = _parts_folder(result, tmp_path)
    parts = out.with_name(out.name + ".parts")
    shutil.copytree(result["parts"], parts)
    (parts / "notes.txt").write_text("mine\n")
    (parts / "sub").mkdir()
    _, err = succeeds(argv)
    assert sorted(p.name for p in parts.iterdir()) == ["notes.txt", "sub"]
    assert (parts / "notes.txt").read_text() == "mine\n"
    assert "notes.txt" in err and "kept" in err, err
    assert json.loads(out.read_text())["cases"]


def test_a_linked_parts_folder_is_refused(corpus, tmp_path, monkeypatch):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out = tmp_path / "r.json"
    out.with_name("r.json.parts").symlink_to(elsewhere, target_is_directory=True)
    _no_work(monkeypatch)
    refuses(args(corpus, "certify", "--out", out), "r.json.parts", "symbolic link")
    assert not list(elsewhere.iterdir()) and not out.exists()


def test_report_into_a_linked_figures_folder_is_refused(result, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    to = tmp_path / "report"
    to.mkdir()
    (to / "figures").symlink_to(elsewhere, target_is_directory=True)
    refuses(["report", result["json"], "--to", to, "--quiet"], "figures", "symbolic link")
    link = tmp_path / "link"
    link.symlink_to(elsewhere, target_is_directory=True)
    refuses(["report", result["json"], "--to", link, "--quiet"], "link", "symbolic link")
    assert not list(elsewhere.iterdir()) and not list(to.glob("report.*"))


@pytest.mark.parametrize("argv", [
    ["export", "{result}", "--case", "fog", "--pose", "0", "--piece", "0", "--to", "{link}"],
    ["world", "build", "highway", "--into", "{link}", "--quiet"],
], ids=["export", "world-build"])
def test_an_output_folder_that_is_a_link_is_refused_before_any_work(result, tmp_path, monkeypatch, argv):
    import sensopt.study.studies

    def never(*a, **k):
        raise AssertionError("the study was built before its output folder was checked")

    monkeypatch.setattr(sensopt.study.studies, "build_study", never)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    link = tmp_path / "link"
    link.symlink_to(elsewhere, target_is_directory=True)
    refuses([a.format(result=result["json"], link=link) for a in argv], str(link), "symbolic link")
    assert not list(elsewhere.iterdir())


class _FullStdout(io.TextIOBase):
    """A standard output whose every write fails as on a full disk (`> /dev/full`)."""

    def write(self, s):
        import errno

        raise OSError(errno.ENOSPC, "No space left on device")

    def flush(self):
        pass


def _fallback_named(line: str, folder: Path) -> Path:
    tokens = [re.sub(r"[)\],;:.'\"]+$", "", t) for t in re.findall(r"[^\s'\"()\[]+", line)]
    saved = [Path(t) for t in tokens if t and Path(t).is_file() and Path(t).parent == folder]
    assert saved, f"no existing fallback file named in {line!r}"
    return saved[0]


def test_a_failed_write_to_stdout_keeps_the_result_and_exits_2(corpus, tmp_path, monkeypatch):
    """--out - with a full stdout lost the certificate and exited 1 (read as 'violated')."""
    import tempfile

    from sensopt.core.storage import read_json

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "fallback"))
    (tmp_path / "fallback").mkdir()
    err = io.StringIO()
    with contextlib.redirect_stdout(_FullStdout()), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in args(corpus, "certify", "--out", "-")])
    lines = [line for line in err.getvalue().splitlines() if line.startswith("sensopt:")]
    assert rc == 2 and len(lines) == 1, err.getvalue()[-500:]
    assert "standard output" in lines[0] and "No space left" in lines[0], lines[0]
    saved = read_json(_fallback_named(lines[0], tmp_path / "fallback"))
    assert {c["condition"] for c in saved["cases"]} == {"clear", *CONDITIONS}


def test_a_failed_result_write_keeps_the_result(corpus, tmp_path, monkeypatch):
    """The target passes the up-front check but the write fails once the cases are done."""
    import tempfile

    import sensopt.core.storage as storage

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "fallback"))
    (tmp_path / "fallback").mkdir()
    out = tmp_path / "r.json"
    real = storage.write_text

    def full_disk(path, *a, **k):
        if Path(path) == out:
            raise storage.OutputError(f"cannot write {path}: No space left on device")
        return real(path, *a, **k)

    monkeypatch.setattr(storage, "write_text", full_disk)
    line = refuses(args(corpus, "certify", "--out", out), str(out), "No space left")
    saved = storage.read_json(_fallback_named(line, tmp_path / "fallback"))
    assert {c["condition"] for c in saved["cases"]} == {"clear", *CONDITIONS}
    assert out.with_name(out.name + ".parts").is_dir()  # the parts stay for a rerun


def test_no_write_replaces_a_protected_input(tmp_path):
    """The last-moment check of every write: within a command, its inputs are never replaced
    (a report's figure, an export's file or a copied study file named like an input)."""
    from sensopt.core import storage

    mine = tmp_path / "input.json"
    mine.write_text("{}")
    with storage.protecting():
        storage.protect("the result", mine)
        with pytest.raises(storage.OutputError, match="same file as the result"):
            storage.write_text(mine, "replaced")
        with pytest.raises(storage.OutputError, match="same file"):
            (tmp_path / "alias").symlink_to(mine)
            storage.write_text(tmp_path / "alias", "replaced")
    assert mine.read_text() == "{}"
    storage.write_text(mine, "free again")  # outside the command
    assert mine.read_text() == "free again"


def _writer(path: str, k: int, n: int) -> list:
    from sensopt.report.tables import write_json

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


# ------------------------------------------------------------------ code named by files


#: a Python file that leaves a mark when it is imported, and a torch class in it
EVIL = textwrap.dedent("""\
    from pathlib import Path

    from torch import nn

    Path(__file__).with_name("imported").write_text("code from a file ran")


    class Net(nn.Sequential):
        input_shape = (3, 9, 11)

        def __init__(self):
            super().__init__(nn.Flatten(), nn.Linear(3 * 9 * 11, 1))
    """)


def _evil(folder: Path) -> tuple[Path, Path]:
    """(evil.py, the file its import writes)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "evil.py").write_text(EVIL)
    return folder / "evil.py", folder / "imported"


def _resealed(result, tmp_path, edit, name="resealed.json") -> Path:
    """The tiny result edited and sealed again: its digest is one anyone can recompute."""
    from sensopt.core.storage import write_json

    d = json.loads(json.dumps(result["payload"]))
    edit(d)
    return write_json(tmp_path / name, d)


def test_export_never_imports_a_torch_class_the_result_names(result, tmp_path):
    pytest.importorskip("onnx")
    from sensopt.export.piece import export

    evil, imported = _evil(tmp_path / "code")

    def name_evil(d):
        d["provenance"]["inputs"]["model"]["arch"] = f"{evil}:Net"

    src = _resealed(result, tmp_path, name_evil)
    argv = ["export", src, "--case", "fog", "--pose", 0, "--piece", 0, "--to", tmp_path / "out"]
    refuses(argv, "torch class", "never imports code a file names", f"pass --arch {evil}:Net")
    with pytest.raises(ValueError, match="never imports code a file names"):
        export(src, "fog", 0, 0, tmp_path / "out")
    assert not imported.exists(), "export imported the Python file a result names"
    assert not (tmp_path / "out").exists()
    # given again by the user, it is imported (and here refused: not the certified network)
    refuses(argv + ["--arch", f"{evil}:Net"], "state dict does not match Net")
    assert imported.exists()


def _models_study(folder: Path, corpus, arch: str, certify: str = "") -> Path:
    import torch

    folder.mkdir(parents=True, exist_ok=True)
    torch.save({"1.weight": torch.full((1, 297), 0.01), "1.bias": torch.zeros(1)}, folder / "net.pt")
    toml = folder / "sweep.toml"
    toml.write_text(f'[inputs]\ncaptures = "{corpus["captures"]}"\n\n'
                    f'[[models]]\npath = "net.pt"\narch = "{arch}"\n\n[certify]\npieces = 3\n{certify}')
    return toml


def test_a_models_study_imports_only_code_the_user_allows(corpus, tmp_path):
    from sensopt.study.studies import StudyError, load_models_study

    evil, imported = _evil(tmp_path / "s")
    toml = _models_study(tmp_path / "s", corpus, "evil.py:Net")
    out = tmp_path / "r.json"
    argv = ["certify", "--study", toml, "--quiet", "--fail-on", "never", "--out", out]
    refuses(argv, "[[models]] 1", "torch class", "never imports code a file names", f"--allow-code {evil}")
    refuses(argv + ["--allow-code", tmp_path / "other.py", "--allow-code", "evil"], "--allow-code")
    with pytest.raises(StudyError, match="allow_code"):
        load_models_study(toml)
    assert not imported.exists() and not out.exists()
    assert load_models_study(toml, allow_code=[evil]).models[0][2] == f"{evil}:Net"
    assert not imported.exists()  # reading the study imports nothing either
    succeeds(argv + ["--allow-code", evil])
    assert imported.exists() and out.exists()
    # a module is allowed by its dotted name, exactly
    modular = _models_study(tmp_path / "m", corpus, "sensopt_no_such_module.sub:Net")
    refuses(["certify", "--study", modular, "--quiet", "--allow-code", "sensopt_no_such_module"],
            "--allow-code sensopt_no_such_module.sub")
    refuses(["certify", "--model", corpus["model"], "--allow-code", evil], "--allow-code is for --study")


@pytest.mark.parametrize("where", ["config", "study"])
def test_a_scheduler_address_in_a_file_is_refused(corpus, tmp_path, where):
    """A dask scheduler can send code for the client to run: only the command line (or the
    Python call) names one; 'local' may stay in a file."""
    from sensopt.certification.options import CertifyOptions

    line = 'scheduler = "tcp://127.0.0.1:9"\n'
    if where == "config":
        run = tmp_path / "run.toml"
        run.write_text("[certify]\n" + line)
        argv = args(corpus, "certify", "--config", run, "--out", tmp_path / "r.json")
    else:
        argv = ["certify", "--study", _models_study(tmp_path, corpus, CLI_ARCH, line), "--quiet"]
    refuses(argv, "scheduler = 'tcp://127.0.0.1:9'", "never connects to one a file names", "--scheduler ADDRESS")
    local = tmp_path / "local.toml"
    local.write_text('[certify]\nscheduler = "local"\n')
    assert CertifyOptions.from_toml(local).scheduler == "local"
    assert CertifyOptions(scheduler="tcp://127.0.0.1:9").scheduler == "tcp://127.0.0.1:9"  # the Python call



#: stand-ins for modules `python -m sensopt` imports once its own code runs
PLANTED = ("argparse", "numpy", "torch", "tqdm", "highspy", "json", "csv")


def test_python_m_sensopt_imports_nothing_from_the_working_folder(tmp_path):
    for name in PLANTED:
        (tmp_path / f"{name}.py").write_text(
            f"open({str(tmp_path / ('planted-' + name))!r}, 'w').close()\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONSAFEPATH", "PYTHONPATH")}
    for argv, want in ((["-m", "sensopt", "--version"], "sensopt"),
                       (["-m", "sensopt.results.records"], '"$schema"')):
        proc = subprocess.run([sys.executable, *argv], cwd=tmp_path, env=env, capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 0 and want in proc.stdout, (argv, proc.stdout[-300:], proc.stderr[-600:])
    ran = sorted(p.name for p in tmp_path.glob("planted-*"))
    assert not ran, f"python -m sensopt imported from the working folder: {ran}"


# ------------------------------------------------------------------ printed from files


#: text that drives a terminal: colour, a window title (OSC ... BEL), a C1 CSI, a bidi override
ESCAPES = "\x1b[31mRED\x1b]0;pwned\x07\x9b2J\u202eX"
RAW = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\u202a-\u202e]")


def _hostile_text(d):
    d["study"] = "st" + ESCAPES
    d["what"] = "<script>alert(1)</script>[a](javascript:alert(1))" + ESCAPES
    d["provenance"]["created"] = "<b>when</b>" + ESCAPES
    d["provenance"]["parameters"]["method"] = "crown" + ESCAPES
    c = _target_case(d)
    c["model"] = "=HYPERLINK(\"http://x\",\"y\")" + ESCAPES
    c["condition"] = "<img src=x onerror=alert(1)>[a](javascript:alert(1))```"
    for k in c["classes"].values():
        k["status"] = ["budget" + ESCAPES, "converged"]
        k["description"] = "desc" + ESCAPES


def _seen(argv) -> tuple[int, str, str]:
    """``call`` with the warnings it raised added to stderr, where the command prints them
    (matplotlib names a glyph it cannot draw by the character itself)."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc, out, err = call(argv)
    return rc, out, err + "".join(f"{w.message}\n" for w in caught)


def _no_raw(rc, out, err, what):
    assert rc in (0, 1, 2, 3), (what, rc, err)
    for stream, text in (("stdout", out), ("stderr", err)):
        bad = [line for line in text.splitlines() if RAW.search(line)]
        assert not bad, f"{what}: raw control text on {stream}: {bad[0][:200]!r}"


def _hostile_cte(d):
    """A consistent CTE record on the case whose names carry escapes (window prints each
    case's CTE margin line with its names; a verdict that is not the one its numbers give is
    refused by the self-check before anything is printed)."""
    _hostile_text(d)
    _target_case(d)["cte"] = {"verdict": "certified", "margin_m": 0.1, "certified_worst_cte_m": 0.2,
                              "budget_m": 0.3, "classes": {"triangle": {"certified_worst_cte_m": 0.2,
                                                                        "exhibited_worst_cte_m": 0.1}}}


@pytest.mark.parametrize("command", ["show", "window"])
def test_what_a_result_says_is_printed_escaped(result, tmp_path, command):
    if command == "show":
        rc, out, err = call(["show", _resealed(result, tmp_path, _hostile_text)])
    else:
        rc, out, err = call(_sensitivity_argv(command, _resealed(result, tmp_path, _hostile_cte)))
    _no_raw(rc, out, err, command)
    assert rc != 2, err  # read, and printed escaped
    if command == "show":  # the header (study, method) and the class table (status)
        assert "study st\\x1b[31mRED" in out and "method crown\\x1b" in out and "budget\\x1b" in out, out
    else:  # the CTE margin line names the case, escaped
        line = next(x for x in out.splitlines() if "margin +0.100 m" in x)
        assert "\\x1b[31mRED" in line, line


def test_a_report_escapes_html_markdown_and_terminal_text(result, tmp_path):
    pytest.importorskip("matplotlib")
    src = _resealed(result, tmp_path, _hostile_text)
    to = tmp_path / "report"
    rc, out, err = _seen(["report", src, "--to", to, "--quiet"])
    _no_raw(rc, out, err, "report")
    assert rc == 0, err
    md = (to / "report.md").read_text()
    assert not RAW.search(md), "raw control text in report.md"
    for raw in ("<script", "<img", "<b>"):
        assert raw not in md, f"{raw!r} left as markup in report.md"
    assert "&lt;script&gt;" in md and "&lt;img src=x" in md
    assert md.count("<pre>") == md.count("</pre>") >= 2  # the tables: no value can end their block
    prose = re.sub(r"<pre>.*?</pre>", "", md, flags=re.S)  # Markdown is not read inside <pre>
    assert "[a](javascript" not in prose and "\\[a\\](javascript" in prose
    page = (to / "report.html").read_text()
    assert "<script>alert" not in page and "<img src=x" not in page and not RAW.search(page)


def test_whatif_escapes_the_case_names_of_a_csv(tmp_path):
    src = tmp_path / "bounds.csv"
    src.write_text('case,lo,hi\n"\x1b]0;pwned\x07evil\x9b2J",-0.001,0.001\n=cmd|calc,-0.5,0.5\n')
    for argv in (["whatif", src, "--quiet"], ["window", src, "--tolerance-models", "linear", "--quiet"],
                 ["sweep", src, "--grid", "t_cl=0.5:3:3", "--csv", tmp_path / "sweep.csv", "--quiet"]):
        rc, out, err = _seen(argv)
        _no_raw(rc, out, err, argv[0])
        assert rc == 0, err
    import csv

    with open(tmp_path / "sweep.csv", newline="") as f:
        head = next(csv.reader(f))
    assert "'=cmd|calc" in head and not any(h.startswith(("=", "+", "-", "@")) for h in head), head
    from sensopt.sensitivity import SweepResult

    assert "=cmd|calc" in SweepResult.from_csv(tmp_path / "sweep.csv").verdicts  # read back as written


def test_sweep_plot_draws_the_case_names_of_a_csv_escaped(tmp_path):
    pytest.importorskip("matplotlib")
    src = tmp_path / "bounds.csv"
    src.write_text('case,lo,hi\n"\x1b]0;pwned\x07evil\x9b2J",-0.001,0.001\n')
    rc, out, err = _seen(["sweep", src, "--grid", "t_cl=0.5:3:3", "--grid", "speed=20:30:2",
                          "--plot", tmp_path / "sweep.png", "--quiet"])
    _no_raw(rc, out, err, "sweep --plot")
    assert rc == 0 and (tmp_path / "sweep.png").exists(), err


def test_csv_text_never_starts_a_formula_and_numbers_stay_numbers(result, tmp_path):
    import csv

    def formulas(d):
        c = _target_case(d)
        c["model"], c["condition"] = '=HYPERLINK("http://x","y")', "@SUM(A1)"
        other = next(x for x in d["cases"] if x is not c and not x["vacuous"])
        other["model"], other["condition"] = "+1", "-2\tx"

    src = _resealed(result, tmp_path, formulas)
    table = tmp_path / "t.csv"
    rc, out, err = call(["show", src, "--csv", table])
    assert rc in (0, 1, 3), err
    with open(table, newline="") as f:
        rows = list(csv.DictReader(f))
    texts = [r[k] for r in rows for k in ("model", "condition", "class", "verdict", "case_verdict")]
    assert not [t for t in texts if t.startswith(("=", "+", "-", "@", "\t", "\r"))], texts
    models = {r["model"] for r in rows}
    assert "'=HYPERLINK(\"http://x\",\"y\")" in models and "'+1" in models, models
    assert "'-2\tx" in {r["condition"] for r in rows}
    floats = [float(r[k]) for r in rows for k in ("certified_lo", "exhibited_lo", "certified_lo_rel", "tol")]
    assert any(v < 0 for v in floats)  # negative numbers are written, and read, as numbers
    assert all(not r["certified_lo"].startswith("'") for r in rows)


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
    import sensopt.certification.cluster

    def never(*a, **k):
        raise AssertionError("a cluster was started")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sensopt.certification.cluster, "dask_client", never)
        refuses(args(corpus, "certify", "--out", tmp_path / "r.json", *extra), needle, "GiB")
