"""Captures: npz and PNG-folder readers, validation, preprocessing."""
from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import pickle
import re
import struct
import tracemalloc
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

import sensopt.captures.folder as folder_module
import sensopt.core.params as params_module
from sensopt.captures import (CONDITION_NAME_RE, MAX_FRAME_PIXELS, CapturesError, Preprocess, area_weights, captures_from_arrays, check_condition_name, read_captures, write_captures)

REFERENCE = (
    Path(__file__).resolve().parents[2] / "shared" / "reference" / "captures_S_clear_fog_4poses.npz"
)
REPO = Path(__file__).resolve().parents[1]
CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u200b-\u200f\u202a-\u202e\u2066-\u2069]")


def frames(rng, P=3, shape=(3, 4, 5)):
    return rng.random((P, *shape))


def sample(rng, P=3, with_route=True):
    clear = frames(rng, P)
    conds = {"fog": frames(rng, P), "night": frames(rng, P)}
    pose = rng.normal(size=(P, 3)) if with_route else None
    station = np.cumsum(rng.random(P)) if with_route else None
    return clear, conds, pose, station


def raises(substring, fn, *args, where=None, **kwargs):
    with pytest.raises(CapturesError) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    assert "\n" not in msg
    assert not CONTROL.search(msg), f"raw control character in {msg!r}"
    assert substring in msg, msg
    if where is not None:
        assert str(where) in msg, msg
    return msg


# ------------------------------------------------------------------ npz round trips


def test_npz_round_trip_float64(tmp_path):
    rng = np.random.default_rng(0)
    clear, conds, pose, station = sample(rng)
    caps = captures_from_arrays(clear, conds, pose, station)
    path = write_captures(tmp_path / "c.npz", caps)
    back = read_captures(path)
    assert back.P == 3 and back.frame_shape == (3, 4, 5)
    assert back.condition_names == ("fog", "night")
    np.testing.assert_array_equal(back.clear, clear)
    for name in conds:
        np.testing.assert_array_equal(back.conditions[name], conds[name])
    np.testing.assert_array_equal(back.pose, pose)
    np.testing.assert_array_equal(back.station, station)
    assert back.clear.dtype == np.float64
    assert back.source == str(path)
    assert back.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


def test_npz_round_trip_float32_and_no_route(tmp_path):
    rng = np.random.default_rng(1)
    clear, conds, _, _ = sample(rng, with_route=False)
    caps = captures_from_arrays(clear, conds)
    back = read_captures(write_captures(tmp_path / "c.npz", caps, dtype=np.float32))
    assert np.max(np.abs(back.clear - clear)) <= 1e-7
    assert back.pose is None and back.station is None
    with np.load(tmp_path / "c.npz") as z:
        assert z["clear"].dtype == np.float32


def test_npz_uint8_read_and_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    clear = rng.integers(0, 256, (2, 3, 4, 5), dtype=np.uint8)
    fog = rng.integers(0, 256, (2, 3, 4, 5), dtype=np.uint8)
    np.savez(tmp_path / "u8.npz", clear=clear, fog=fog)
    caps = read_captures(tmp_path / "u8.npz")
    np.testing.assert_array_equal(caps.clear, clear / 255.0)
    np.testing.assert_array_equal(caps.conditions["fog"], fog / 255.0)
    back = read_captures(write_captures(tmp_path / "again.npz", caps, dtype=np.uint8))
    np.testing.assert_array_equal(back.clear, caps.clear)
    np.testing.assert_array_equal(back.conditions["fog"], caps.conditions["fog"])
    with np.load(tmp_path / "again.npz") as z:
        np.testing.assert_array_equal(z["clear"], clear)


def test_npz_mixed_float_widths_and_key_order(tmp_path):
    rng = np.random.default_rng(3)
    np.savez(
        tmp_path / "m.npz",
        clear=rng.random((2, 1, 2, 2)).astype(np.float16),
        night=rng.random((2, 1, 2, 2)).astype(np.float32),
        fog=rng.random((2, 1, 2, 2)),
        station=np.array([0, 5], dtype=np.int64),
    )
    caps = read_captures(tmp_path / "m.npz")
    assert caps.condition_names == ("night", "fog")
    assert caps.station.dtype == np.float64


def test_write_rejects_other_dtypes(tmp_path):
    caps = captures_from_arrays(np.zeros((1, 1, 1, 1)), {"fog": np.ones((1, 1, 1, 1))})
    raises("unsupported frame dtype", write_captures, tmp_path / "x.npz", caps, dtype=np.int16)


# ------------------------------------------------------------------ npz errors


def _save(tmp_path, name="bad.npz", **arrays):
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


Z = np.zeros((2, 3, 4, 5))
H = np.full((2, 3, 4, 5), 0.5)


@pytest.mark.parametrize(
    "arrays, substring",
    [
        ({"fog": H}, "missing 'clear'"),
        ({"clear": Z}, "no condition array"),
        ({"clear": Z, "pose": np.zeros((2, 3))}, "no condition array"),
        ({"clear": Z[0], "fog": H[0]}, "must be 4-D"),
        ({"clear": Z, "fog": H[:, :, :3]}, "shape mismatch: fog has shape (2, 3, 3, 5) but clear has (2, 3, 4, 5)"),
        ({"clear": Z.astype(np.uint8), "fog": H.astype(np.float32)}, "dtype mismatch"),
        ({"clear": Z, "fog": H.astype(np.uint8)}, "dtype mismatch"),
        ({"clear": Z.astype(np.int16), "fog": H}, "clear has unsupported dtype int16"),
        ({"clear": Z, "fog": H.astype(np.int32)}, "fog has unsupported dtype int32"),
        ({"clear": Z, "fog": H > 0}, "fog has unsupported dtype bool"),
        ({"clear": Z, "fog": H.astype(np.complex128)}, "fog has unsupported dtype complex128"),
        ({"clear": Z, "fog": np.where(np.arange(120).reshape(Z.shape) < 3, np.nan, 0.5)}, "fog holds 3 non-finite values (3 NaN, 0 inf)"),
        ({"clear": np.where(np.arange(120).reshape(Z.shape) < 2, np.inf, 0.0), "fog": H}, "clear holds 2 non-finite values (0 NaN, 2 inf)"),
        ({"clear": Z - 0.25, "fog": H}, "clear values outside [0, 1]: min -0.25, max -0.25"),
        ({"clear": Z, "fog": H * 3}, "fog values outside [0, 1]: min 1.5, max 1.5"),
        ({"clear": Z[:0], "fog": H[:0]}, "no poses (P = 0"),
        ({"clear": Z, "fog": H, "pose": np.zeros((2, 2))}, "pose must have shape (P, 3) = (2, 3), got (2, 2)"),
        ({"clear": Z, "fog": H, "station": np.zeros((3,))}, "station must have shape (P,) = (2,), got (3,)"),
        ({"clear": Z, "fog": H, "pose": np.array([[0, 0, np.nan], [0, 0, 0]])}, "pose holds 1 non-finite"),
        ({"clear": Z, "fog": H, "station": np.array([0.0, np.inf])}, "station holds 1 non-finite"),
    ],
)
def test_npz_errors(tmp_path, arrays, substring):
    path = _save(tmp_path, **arrays)
    raises(substring, read_captures, path, where=path)


def test_npz_object_array_is_refused_without_unpickling(tmp_path):
    path = tmp_path / "obj.npz"
    obj = np.empty(Z.shape, dtype=object)
    obj[...] = 0.5
    np.savez(path, clear=Z, fog=obj)  # savez pickles object arrays; the reader must not
    raises("fog has unsupported dtype object", read_captures, path, where=path)


def test_missing_truncated_and_foreign_files(tmp_path):
    raises("no such file", read_captures, tmp_path / "nope.npz", where=tmp_path / "nope.npz")
    good = _save(tmp_path, "good.npz", clear=Z, fog=H)
    data = good.read_bytes()
    for name, blob in [
        ("cut.npz", data[: len(data) // 2]),
        ("empty.npz", b""),
        ("text.npz", b"hello, not an archive\n"),
    ]:
        (tmp_path / name).write_bytes(blob)
        raises("not a readable npz archive", read_captures, tmp_path / name, where=tmp_path / name)
    np.save(tmp_path / "single.npy", Z)
    raises("not an npz archive", read_captures, tmp_path / "single.npy")


# ------------------------------------------------------------------ in-memory


def test_from_arrays_validates_with_the_same_checks():
    raises("in-memory captures: shape mismatch", captures_from_arrays, Z, {"fog": H[:1]})
    raises("fog values outside [0, 1]", captures_from_arrays, Z, {"fog": H * 3}, source="mine.npz")
    raises("mine.npz", captures_from_arrays, Z, {"fog": H * 3}, source="mine.npz")
    raises("no condition array", captures_from_arrays, Z, {})
    raises("reserved", captures_from_arrays, Z, {"pose": H})
    raises("pose must have shape", captures_from_arrays, Z, {"fog": H}, pose=np.zeros(3))


def test_captures_record_is_frozen_and_content_addressed():
    rng = np.random.default_rng(4)
    clear, conds, pose, station = sample(rng)
    a = captures_from_arrays(clear, conds, pose, station)
    b = captures_from_arrays(clear.copy(), dict(conds), pose, station)
    assert a.sha256 == b.sha256 and len(a.sha256) == 64
    clear[0, 0, 0, 0] = 0.0 if clear[0, 0, 0, 0] else 1.0
    assert captures_from_arrays(clear, conds, pose, station).sha256 != a.sha256
    assert not np.shares_memory(a.clear, clear)  # inputs are copied
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.source = "x"
    with pytest.raises(ValueError):
        a.clear[0, 0, 0, 0] = 0.5  # read-only
    u8 = captures_from_arrays(np.full((1, 1, 1, 1), 51, np.uint8), {"fog": np.zeros((1, 1, 1, 1), np.uint8)})
    f64 = captures_from_arrays(np.full((1, 1, 1, 1), 0.2), {"fog": np.zeros((1, 1, 1, 1))})
    assert u8.sha256 == f64.sha256


def test_select_and_segment():
    rng = np.random.default_rng(5)
    clear, conds, pose, station = sample(rng, P=5)
    caps = captures_from_arrays(clear, conds, pose, station)
    sub = caps.select(stride=2)
    assert sub.P == 3
    np.testing.assert_array_equal(sub.clear, clear[::2])
    np.testing.assert_array_equal(sub.conditions["night"], conds["night"][::2])
    np.testing.assert_array_equal(sub.pose, pose[::2])
    np.testing.assert_array_equal(sub.station, station[::2])
    assert sub.sha256 != caps.sha256
    only = caps.select(conditions=["night"])
    assert only.condition_names == ("night",)
    assert caps.select(conditions="fog").condition_names == ("fog",)
    assert caps.select().sha256 == caps.sha256
    c, n = caps.segment("night")
    np.testing.assert_array_equal(n, conds["night"])
    np.testing.assert_array_equal(c, clear)
    msg = raises("unknown condition 'rain'", caps.select, conditions=["fog", "rain"])
    assert "available: fog, night" in msg
    raises("unknown condition 'snow'; available: fog, night", caps.segment, "snow")
    raises("stride must be a positive integer", caps.select, stride=0)


# ------------------------------------------------------------------ preprocessing


def test_area_downsample_integer_ratio_is_block_mean():
    rng = np.random.default_rng(6)
    x = rng.integers(0, 256, (2, 3, 12, 20)).astype(np.float64)  # exact sums in any order
    y = Preprocess(size=(5, 4)).apply(x)
    block = x.reshape(2, 3, 4, 3, 5, 4).mean(axis=(3, 5))
    np.testing.assert_array_equal(y, block)
    z = rng.random((1, 3, 24, 64))
    np.testing.assert_allclose(
        Preprocess(size=(16, 6)).apply(z), z.reshape(1, 3, 6, 4, 16, 4).mean(axis=(3, 5)), rtol=0, atol=1e-15
    )


def test_area_downsample_non_integer_ratio():
    w = area_weights(5, 3)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(w[0], [0.6, 0.4, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(w[1], [0, 0.2, 0.6, 0.2, 0], atol=1e-15)
    const = np.full((1, 3, 37, 53), 0.3)
    y = Preprocess(size=(11, 7)).apply(const)
    assert y.shape == (1, 3, 7, 11)
    np.testing.assert_allclose(y, 0.3, rtol=0, atol=1e-15)
    x = np.random.default_rng(7).random((1, 1, 37, 53))
    y = Preprocess(size=(11, 7)).apply(x)
    assert abs(y.mean() - x.mean()) < 1e-14  # every input pixel counts with the same total weight


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 200), st.integers(1, 200))
def test_area_weights_rows_sum_to_one_and_columns_share_area(n_in, n_out):
    w = area_weights(n_in, n_out)
    assert w.shape == (n_out, n_in) and (w >= 0).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=0, atol=1e-13)
    np.testing.assert_allclose(w.sum(axis=0), n_out / n_in, rtol=1e-13)


def test_preprocess_is_linear():
    rng = np.random.default_rng(8)
    a, b = rng.random((2, 2, 3, 48, 64))
    pre = Preprocess(crop_rows=(10, 41), crop_cols=(3, 60), size=(13, 7))
    for s in (0.0, 0.3, 0.77, 1.0):
        lhs = pre.apply(a + s * (b - a))
        pa, pb = pre.apply(a), pre.apply(b)
        np.testing.assert_allclose(lhs, pa + s * (pb - pa), rtol=0, atol=1e-12)


def test_preprocess_crop_and_spec_errors(tmp_path):
    x = np.zeros((1, 3, 48, 64))
    pre = Preprocess(crop_rows=(12, 36), crop_cols=(8, 40))
    np.testing.assert_array_equal(pre.apply(np.arange(48 * 64.0).reshape(1, 1, 48, 64))[0, 0, 0, :2], [776, 777])
    assert pre.apply(x).shape == (1, 3, 24, 32)
    raises("crop_rows (240, 450) reach past the frame height 48", Preprocess(crop_rows=(240, 450)).apply, x)
    raises("crop_cols (0, 65) reach past the frame width 64", Preprocess(crop_cols=(0, 65)).apply, x)
    raises("0 <= start < stop", Preprocess, crop_rows=(5, 5))
    raises("0 <= start < stop", Preprocess, crop_cols=(-1, 5))
    raises("size must be positive", Preprocess, size=(0, 4))
    raises("pair of integers", Preprocess, size=(8.5, 4))
    raises("unknown preprocess key(s) scale", Preprocess.from_dict, {"scale": 2})
    bad = tmp_path / "p.toml"
    bad.write_text("crop_rows = [1, \n")
    raises("not valid TOML", Preprocess.from_toml, bad, where=bad)
    good = tmp_path / "q.toml"
    good.write_text("crop_rows = [240, 450]\nsize = [84, 28]\n")
    assert Preprocess.from_toml(good) == Preprocess(crop_rows=(240, 450), size=(84, 28))
    raises("no such file", Preprocess.from_toml, tmp_path / "none.toml")


# ------------------------------------------------------------------ PNG folders


def png16(path, arr):
    """A 16-bit PNG (grey, grey+alpha, RGB or RGBA by channel count), Paeth-filtered."""
    h, w, ch = arr.shape
    ctype = {1: 0, 2: 4, 3: 2, 4: 6}[ch]
    raw = arr.astype(">u2").reshape(h, w * ch).view(np.uint8).reshape(h, -1).astype(np.int32)
    bpp = 2 * ch
    a = np.zeros_like(raw)
    a[:, bpp:] = raw[:, :-bpp]
    b = np.zeros_like(raw)
    b[1:] = raw[:-1]
    c = np.zeros_like(raw)
    c[1:, bpp:] = raw[:-1, :-bpp]
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    pred = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
    filtered = ((raw - pred) % 256).astype(np.uint8)
    body = np.concatenate([np.full((h, 1), 4, np.uint8), filtered], axis=1).tobytes()

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 16, ctype, 0, 0, 0)
    Path(path).write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(body)) + chunk(b"IEND", b"")
    )


def make_folder(root, P=3, size=(64, 48), conditions=("fog", "night"), seed=9, poses=True):
    rng = np.random.default_rng(seed)
    w, h = size
    truth = {}
    for label in ("clear", *conditions):
        (root / label).mkdir(parents=True)
        imgs = rng.integers(0, 256, (P, h, w, 3), dtype=np.uint8)
        for i in range(P):
            Image.fromarray(imgs[i], "RGB").save(root / label / f"{i:04d}.png")
        truth[label] = imgs.transpose(0, 3, 1, 2) / 255.0
    if poses:
        lines = ["station,x,y,yaw"] + [f"{2.5 * i},{i},{-i},{0.1 * i}" for i in range(P)]
        (root / "poses.csv").write_text("\n".join(lines) + "\n")
    return truth


def block(x, rows, out_hw):
    x = x[:, :, rows[0]:rows[1]]
    n, c, h, w = x.shape
    oh, ow = out_hw
    return x.reshape(n, c, oh, h // oh, ow, w // ow).mean(axis=(3, 5))


def test_png_folder_full_size(tmp_path):
    truth = make_folder(tmp_path / "run")
    caps = read_captures(tmp_path / "run")
    assert caps.P == 3 and caps.frame_shape == (3, 48, 64)
    assert caps.condition_names == ("fog", "night")
    np.testing.assert_array_equal(caps.clear, truth["clear"])
    np.testing.assert_array_equal(caps.conditions["night"], truth["night"])
    np.testing.assert_array_equal(caps.station, [0.0, 2.5, 5.0])
    np.testing.assert_array_equal(caps.pose[2], [2.0, -2.0, 0.2])
    assert len(caps.sha256) == 64
    assert read_captures(tmp_path / "run").sha256 == caps.sha256


def test_png_folder_preprocessed_by_spec_and_by_toml(tmp_path):
    truth = make_folder(tmp_path / "run", poses=False)
    pre = Preprocess(crop_rows=(12, 36), size=(16, 6))
    caps = read_captures(tmp_path / "run", preprocess=pre)
    assert caps.frame_shape == (3, 6, 16) and caps.pose is None
    np.testing.assert_allclose(caps.clear, block(truth["clear"], (12, 36), (6, 16)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(caps.conditions["fog"], block(truth["fog"], (12, 36), (6, 16)), rtol=0, atol=1e-15)
    (tmp_path / "run" / "preprocess.toml").write_text("crop_rows = [12, 36]\nsize = [16, 6]\n")
    by_toml = read_captures(tmp_path / "run")
    np.testing.assert_array_equal(by_toml.clear, caps.clear)
    assert read_captures(tmp_path / "run", preprocess=Preprocess()).frame_shape == (3, 48, 64)
    assert read_captures(tmp_path / "run", preprocess={"size": (32, 24)}).frame_shape == (3, 24, 32)
    # blending frames before or after preprocessing agrees
    s = 0.37
    blend_full = truth["clear"] + s * (truth["fog"] - truth["clear"])
    c, f = caps.segment("fog")
    np.testing.assert_allclose(pre.apply(blend_full), c + s * (f - c), rtol=0, atol=1e-12)


def test_png_modes_and_depths(tmp_path):
    rng = np.random.default_rng(10)
    root = tmp_path / "modes"
    (root / "clear").mkdir(parents=True)
    (root / "fog").mkdir()
    grey = rng.integers(0, 256, (6, 8), dtype=np.uint8)
    rgba = rng.integers(0, 256, (6, 8, 4), dtype=np.uint8)
    rgb16 = rng.integers(0, 65536, (6, 8, 3))
    grey16 = rng.integers(0, 65536, (6, 8))
    rgba16 = rng.integers(0, 65536, (6, 8, 4))
    la16 = rng.integers(0, 65536, (6, 8, 2))
    Image.fromarray(grey, "L").save(root / "clear" / "0000.png")
    Image.fromarray(rgba, "RGBA").save(root / "clear" / "0001.png")
    Image.fromarray(rgba[..., :3], "RGB").convert("P", palette=Image.Palette.ADAPTIVE, colors=16).save(
        root / "clear" / "0002.png"
    )
    png16(root / "fog" / "0000.png", rgb16)
    Image.fromarray(grey16.astype(np.uint16)).save(root / "fog" / "0001.png")
    png16(root / "fog" / "0002.png", rgba16)
    png16(root / "clear" / "0003.png", la16)
    png16(root / "fog" / "0003.png", grey16[..., None])
    caps = read_captures(root)
    c, f = caps.segment("fog")
    np.testing.assert_array_equal(c[0], np.broadcast_to(grey / 255.0, (3, 6, 8)))
    np.testing.assert_array_equal(c[1], rgba[..., :3].transpose(2, 0, 1) / 255.0)
    pal = np.asarray(Image.open(root / "clear" / "0002.png").convert("RGB"))
    np.testing.assert_array_equal(c[2], pal.transpose(2, 0, 1) / 255.0)
    np.testing.assert_array_equal(c[3], np.broadcast_to(la16[..., 0] / 65535.0, (3, 6, 8)))
    np.testing.assert_array_equal(f[0], rgb16.transpose(2, 0, 1) / 65535.0)
    np.testing.assert_array_equal(f[1], np.broadcast_to(grey16 / 65535.0, (3, 6, 8)))
    np.testing.assert_array_equal(f[2], rgba16[..., :3].transpose(2, 0, 1) / 65535.0)
    np.testing.assert_array_equal(f[3], np.broadcast_to(grey16 / 65535.0, (3, 6, 8)))


def test_png_folder_errors(tmp_path):
    root = tmp_path / "a"
    root.mkdir()
    raises("no clear/ subfolder", read_captures, root, where=root)
    (root / "clear").mkdir()
    raises("no condition folder", read_captures, root, where=root)

    b = tmp_path / "b"
    make_folder(b, P=3)
    (b / "fog" / "0001.png").unlink()
    raises("missing frame fog/0001.png", read_captures, b, where=b)

    c = tmp_path / "c"
    make_folder(c, P=2)
    Image.new("RGB", (64, 40)).save(c / "night" / "0001.png")
    raises("frame size 64x40 differs from clear/0000.png (64x48", read_captures, c, where="0001.png")

    d = tmp_path / "d"
    make_folder(d, P=2)
    good = (d / "fog" / "0001.png").read_bytes()
    (d / "fog" / "0001.png").write_bytes(good[: len(good) // 2])
    raises("unreadable PNG", read_captures, d, where=d / "fog" / "0001.png")
    (d / "fog" / "0001.png").write_bytes(b"GIF89a not a png")
    raises("unreadable PNG (not a PNG file)", read_captures, d)

    e = tmp_path / "e"
    make_folder(e, P=2)
    raises("crop_rows (240, 450) reach past the frame height 48", read_captures, e, Preprocess(crop_rows=(240, 450)))
    (e / "preprocess.toml").write_text("crop_rows = [240, 450]\nsize = [84, 28]\n")
    raises("reach past the frame height 48", read_captures, e, where=e / "preprocess.toml")
    (e / "preprocess.toml").write_text("crop = [1, 2]\n")
    raises("unknown preprocess key(s) crop", read_captures, e, where=e / "preprocess.toml")
    (e / "preprocess.toml").unlink()
    (e / "poses.csv").write_text("station,x,y\n0,0,0\n1,1,1\n")
    raises("header must name the columns station,x,y,yaw", read_captures, e, where="poses.csv")
    (e / "poses.csv").write_text("station,x,y,yaw\n0,0,0,0\n")
    raises("1 pose rows but 2 frames", read_captures, e)
    (e / "poses.csv").write_text("station,x,y,yaw\n0,0,0,0\n1,one,0,0\n")
    raises("line 3 holds a non-number", read_captures, e)
    (e / "poses.csv").write_text("station,x,y,yaw\n0,0,0,0\n1,nan,0,0\n")
    raises("pose holds 1 non-finite", read_captures, e)
    (e / "poses.csv").unlink()
    (e / "clear" / "first.png").write_bytes(b"")
    raises("clear/first.png is not named by a frame index", read_captures, e)


# ------------------------------------------------------------------ reference sample


@pytest.mark.skipif(not REFERENCE.is_file(), reason="shared reference captures not present")
def test_reference_captures():
    caps = read_captures(REFERENCE)
    assert caps.P == 4
    assert caps.clear.shape == (4, 3, 28, 84)
    assert caps.condition_names == ("fog",)
    assert caps.conditions["fog"].shape == (4, 3, 28, 84)
    assert caps.sha256 == hashlib.sha256(REFERENCE.read_bytes()).hexdigest()


# ------------------------------------------------------------------ hostile input: names

TRAVERSAL = "../../../../tmp/x"
HOSTILE_NAMES = [
    TRAVERSAL,
    "fog\nrain",
    "\x1b[31mfog",
    "fog\r",
    "fog\n",  # '$' in a regex would let this one through
    "a/b",
    "a\\b",
    "..",
    ".hidden",
    "-fog",
    "_fog",
    "fog bank",
    "fog\t",
    "f\u00f6g",  # non-ASCII
    "fog\u202e",  # right-to-left override
    "x" * 65,
    "",
]


def _zip_npz(path, members):
    """An npz written member by member, the names exactly as given (zipfile keeps them)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as z:
        for name, value in members.items():
            if isinstance(value, bytes):
                data = value
            else:
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(value), allow_pickle=True)
                data = buf.getvalue()
            z.writestr(zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0)), data)
    return path


def _shown_prefix(name):
    return ascii(name)[:40]


@pytest.mark.parametrize("name", HOSTILE_NAMES, ids=[ascii(n)[:20] for n in HOSTILE_NAMES])
def test_hostile_condition_name_in_npz_is_refused(tmp_path, name):
    path = _zip_npz(tmp_path / "names.npz", {"clear.npy": Z, name + ".npy": H})
    msg = raises("condition name", read_captures, path, where=path)
    assert _shown_prefix(name) in msg  # named through ascii(), never raw


@pytest.mark.parametrize("name", HOSTILE_NAMES + ["fo\x00g", "Clear", "CLEAR", "Pose", "station"],
                         ids=[ascii(n)[:20] for n in HOSTILE_NAMES + ["fo\x00g", "Clear", "CLEAR", "Pose", "station"]])
def test_hostile_condition_name_in_memory_is_refused(name):
    msg = raises("condition name", captures_from_arrays, Z, {"fog": H, name: H})
    assert _shown_prefix(name) in msg or repr(name) in msg


def test_reserved_names_in_any_case_and_case_twins_are_refused(tmp_path):
    raises("condition name 'Clear' is reserved (clear, pose, station)", captures_from_arrays, Z, {"Clear": H})
    raises("differ only in letter case", captures_from_arrays, Z, {"fog": H, "Fog": H})
    path = _zip_npz(tmp_path / "twins.npz", {"clear.npy": Z, "FOG.npy": H, "fog.npy": H})
    raises("condition names 'FOG' and 'fog' differ only in letter case", read_captures, path, where=path)
    raises("condition name of type int is not a string", captures_from_arrays, Z, {1: H})


def test_npz_members_must_be_distinct_npy_arrays(tmp_path):
    path = _zip_npz(tmp_path / "readme.npz", {"clear.npy": Z, "fog.npy": H, "README.txt": b"hi"})
    raises("archive member 'README.txt' is not an .npy array", read_captures, path, where=path)
    path = _zip_npz(tmp_path / "twice.npz", {"clear.npy": Z, "fog.npy": H})
    with pytest.warns(UserWarning, match="Duplicate name"), zipfile.ZipFile(path, "a") as z:
        z.writestr("fog.npy", b"")
    raises("archive member 'fog.npy' appears twice", read_captures, path, where=path)
    path = _zip_npz(tmp_path / "nested.npz", {"clear.npy": Z, "x/../fog.npy": H})
    raises("condition name 'x/../fog' is not allowed", read_captures, path, where=path)


@pytest.mark.parametrize("name", ["fog\nrain", "\x1b[31mfog", "Clear", "fog bank", "_thumbs"])
def test_hostile_condition_folder_is_refused_before_any_frame_is_read(tmp_path, name):
    root = tmp_path / "run"
    make_folder(root, P=2, conditions=("fog",), poses=False)
    (root / name).mkdir()
    for i in range(2):
        (root / name / f"{i:04d}.png").write_bytes(b"not a png")  # decoding it would fail
    msg = raises("condition name", read_captures, root, where=root)
    assert _shown_prefix(name) in msg or repr(name) in msg


def test_hostile_frame_file_name_is_escaped(tmp_path):
    root = tmp_path / "run"
    make_folder(root, P=1, conditions=("fog",), poses=False)
    (root / "clear" / "\x1b[2J0.png").write_bytes(b"")
    raises("clear/'\\x1b[2J0.png' is not named by a frame index", read_captures, root)
    (root / "clear" / "\x1b[2J0.png").unlink()
    (root / "clear" / "0001\n.png").write_bytes((root / "clear" / "0000.png").read_bytes())
    raises("clear/'0001\\n.png' is not named by a frame index", read_captures, root)


def test_oversized_frame_and_pose_files_are_refused_before_reading(tmp_path, monkeypatch):
    root = tmp_path / "run"
    make_folder(root, P=2, conditions=("fog",))
    with open(root / "poses.csv", "a") as f:
        f.write("#" * 2000 + "\n")
    raises("file of 2", read_captures, root, where=root / "poses.csv")
    (root / "poses.csv").unlink()
    _limit(monkeypatch, 4 * 1000)  # 1000 bytes per PNG file: each frame file is larger
    raises("the PNG file is", read_captures, root, where=root / "clear" / "0000.png")


def test_error_messages_never_carry_raw_control_characters():
    e = CapturesError("run\x1b[0m.npz", "bad\nname \x07 \u202e end")
    assert str(e) == "run\\x1b[0m.npz: bad name \\x07 \\u202e end"
    assert pickle.loads(pickle.dumps(e)).args == e.args  # one-argument form rebuilds it


def _names_of_shipped_studies():
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        tomllib = pytest.importorskip("tomli")
    names = set()

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key in ("conditions", "train_conditions") and isinstance(value, list):
                    names.update(value)
                walk(value)
        elif isinstance(node, list):
            for item in node:
                walk(item)

    for toml in sorted((REPO / "studies").rglob("*.toml")):
        walk(tomllib.loads(toml.read_text()))
    return names


def test_every_shipped_condition_name_is_valid():
    from sensopt.study import synthetic
    from sensopt.sim import conditions as world_conditions

    names = set(synthetic.CONDITIONS) | set(world_conditions.CONDITIONS) | _names_of_shipped_studies()
    assert {"fog", "night", "low_sun"} <= names
    for name in sorted(names - {"clear"}):
        assert check_condition_name(name) == name
        assert CONDITION_NAME_RE.fullmatch(name)
    for name in ("rain-2", "fog.dense", "night+rain", "0", "A" * 64):
        assert check_condition_name(name, "x.npz") == name
    raises("x.npz: condition name 'a/b' is not allowed", check_condition_name, "a/b", "x.npz")
    raises("reserved", check_condition_name, "clear")


# ------------------------------------------------------------------ hostile input: memory


def _npy_header_only(shape, dtype="<f8", payload=b"\0" * 64):
    """A valid npy (format 2.0) header declaring ``shape``, then only ``payload``."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_2_0(
        buf, {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": tuple(shape)})
    return buf.getvalue() + payload


def _limit(monkeypatch, n):
    monkeypatch.setattr(params_module, "memory_limit", lambda: n)


def _traced_peak(fn, *args):
    tracemalloc.start()
    try:
        with pytest.raises(CapturesError) as info:
            fn(*args)
        return tracemalloc.get_traced_memory()[1], str(info.value)
    finally:
        tracemalloc.stop()


def test_huge_declared_array_is_refused_from_its_header(tmp_path, monkeypatch):
    path = _zip_npz(tmp_path / "huge.npz",
                    {"clear.npy": _npy_header_only((35, 1024, 1024, 128)), "fog.npy": H})
    _limit(monkeypatch, 16 * 2**30)
    peak, msg = _traced_peak(read_captures, path)
    assert peak < 64 * 2**20, f"allocated {peak / 2**30:.2f} GiB before refusing"
    assert "\n" not in msg and str(path) in msg
    assert ("clear declares shape (35, 1024, 1024, 128) of float64 = 35 GiB, over the memory "
            "limit of 16 GiB") in msg, msg


def test_absurd_declared_array_is_refused_with_the_real_limit(tmp_path):
    shape = (10**6, 3, 10**5, 10**5)  # 2.4e17 bytes: more than any machine
    path = _zip_npz(tmp_path / "absurd.npz", {"clear.npy": Z, "fog.npy": _npy_header_only(shape, "<f4")})
    peak, msg = _traced_peak(read_captures, path)
    assert peak < 64 * 2**20
    assert f"fog declares shape {shape} of float32 =" in msg and "over the memory limit" in msg, msg


def test_truncated_member_and_total_size_are_refused_before_reading(tmp_path, monkeypatch):
    path = _zip_npz(tmp_path / "short.npz", {"clear.npy": _npy_header_only((2, 3, 4, 5)), "fog.npy": H})
    raises("clear declares shape (2, 3, 4, 5) of float64 = 960 bytes of data but its archive member "
           "holds only 64 (truncated or corrupt)", read_captures, path, where=path)
    path = _save(tmp_path, "small.npz", clear=Z, fog=H)
    size = path.stat().st_size
    _limit(monkeypatch, size + 2000)  # each array (960 bytes) fits; with float64 copies they do not
    raises("reading these arrays (stored and as float64) needs", read_captures, path, where=path)
    _limit(monkeypatch, size - 1)
    raises("the file is", read_captures, path, where=path)
    _limit(monkeypatch, size + 4000)
    assert read_captures(path).P == 2


def test_object_arrays_are_never_unpickled(tmp_path):
    marker = tmp_path / "marker"

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    obj = np.empty((1, 1, 1, 1), dtype=object)
    obj[0, 0, 0, 0] = Exploit()
    for key in ("clear", "fog", "pose"):
        members = {"clear.npy": Z[:1, :1, :1, :1], "fog.npy": H[:1, :1, :1, :1], f"{key}.npy": obj}
        path = _zip_npz(tmp_path / f"obj_{key}.npz", members)
        raises(f"{key} has unsupported dtype object", read_captures, path, where=path)
    record = np.zeros((2, 3, 4, 5), dtype=[("v", "f8"), ("o", "O")])
    path = _zip_npz(tmp_path / "record.npz", {"clear.npy": Z, "fog.npy": record})
    raises("fog has unsupported dtype object", read_captures, path)
    assert not marker.exists()


def _png_header_only(width, height, body=b"\0" * 16):
    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + chunk(b"IEND", b"")


@pytest.mark.parametrize("size, substring", [
    ((100_000, 100_000), "PNG frame of 100000x100000 pixels (W x H) is too large to decode safely"),
    ((9000, 9000), f"(at most {MAX_FRAME_PIXELS} pixels)"),
    ((0, 48), "header declares an empty 0x48 image"),
])
def test_absurd_png_size_is_refused_from_its_header(tmp_path, size, substring):
    root = tmp_path / "run"
    for label in ("clear", "fog"):
        (root / label).mkdir(parents=True)
        (root / label / "0000.png").write_bytes(_png_header_only(*size))
    peak, msg = _traced_peak(read_captures, root)
    assert peak < 64 * 2**20
    assert substring in msg and "clear/0000.png" in msg, msg


def test_png_folder_memory_estimate_precedes_decoding(tmp_path, monkeypatch):
    root = tmp_path / "run"
    make_folder(root, P=3, poses=False)

    def no_decoding(*args):
        raise AssertionError("a frame was decoded")

    monkeypatch.setattr(folder_module, "decode_png", no_decoding)
    _limit(monkeypatch, 100_000)
    raises("3 poses x 3 folders of 64x48 frames (as 64x48 float64) need", read_captures, root, where=root)
    raises("(as 16x6 float64) need", read_captures, root, Preprocess(size=(16, 6)))


@pytest.mark.parametrize("max_pixels", [1000, 2000])  # error (> 2x the limit) and warning
def test_pillow_decompression_bomb_is_one_line(tmp_path, monkeypatch, max_pixels):
    root = tmp_path / "run"
    make_folder(root, P=1, conditions=("fog",), poses=False)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", max_pixels)  # 64x48 = 3072 pixels
    raises("PNG frame too large to decode safely (Pillow:", read_captures, root,
           where=root / "clear" / "0000.png")


# ------------------------------------------------------------------ hostile input: frames


@pytest.mark.parametrize("clear, fog, substring", [
    (Z, np.where(np.arange(120).reshape(Z.shape) < 1, np.nan, 0.5), "fog holds 1 non-finite values (1 NaN, 0 inf)"),
    (Z, np.where(np.arange(120).reshape(Z.shape) < 1, -np.inf, 0.5), "fog holds 1 non-finite values (0 NaN, 1 inf)"),
    (Z + 1.0000001, H, "clear values outside [0, 1]"),
    (Z, H - 0.6, "fog values outside [0, 1]: min -0.1"),
    (Z, H.astype(np.int64), "fog has unsupported dtype int64"),
    (Z, H > 0, "fog has unsupported dtype bool"),
    (Z, H.astype(np.complex64), "fog has unsupported dtype complex64"),
    (Z, H.astype(object), "fog has unsupported dtype object"),
    (Z, np.full(Z.shape, "a"), "fog has unsupported dtype <U1"),
    (Z, H[:, :2], "shape mismatch: fog has shape (2, 2, 4, 5) but clear has (2, 3, 4, 5)"),
    (Z, H[:1], "shape mismatch"),
    (Z[:0], H[:0], "clear holds no poses (P = 0"),
    (Z[:, :, :0], H[:, :, :0], "empty frame shape"),
    (Z, [[1.0], [1.0, 2.0]], "fog is not an array"),
    (Z.astype(np.uint8), H, "dtype mismatch"),
])
def test_bad_frames_in_memory_are_one_line(clear, fog, substring):
    raises(substring, captures_from_arrays, clear, {"fog": fog}, where="in-memory captures")


# ------------------------------------------------------------------ sizes and special files


def test_a_preprocess_size_beyond_the_memory_rule_is_refused_before_allocating(tmp_path):
    """An npz --preprocess size of 40000^2: 115 GB of float64 frames, refused by the rule."""
    pre = Preprocess(size=(200_000, 200_000))
    raises("to 200000x200000 (W x H) would need about", pre.apply, np.zeros((1, 3, 9, 11)))
    path = _save(tmp_path, "small.npz", clear=Z, fog=H)
    msg = raises("would need about", read_captures, path, preprocess={"size": [40_000, 40_000]}, where=path)
    assert "half of the memory" in msg
    raises("size 2000000 is beyond", Preprocess, size=(2_000_000, 4))


def test_a_poses_csv_that_is_not_a_regular_file_is_refused_not_skipped(tmp_path):
    root = tmp_path / "run"
    make_folder(root, P=2, conditions=("fog",))
    (root / "poses.csv").unlink()
    os.mkfifo(root / "poses.csv")
    raises("not a regular file but a FIFO", read_captures, root, where=root / "poses.csv")
