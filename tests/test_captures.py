"""Captures: npz and PNG-folder readers, validation, preprocessing."""
from __future__ import annotations

import dataclasses
import hashlib
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from sensopt.captures import (
    Captures,
    CapturesError,
    Preprocess,
    area_weights,
    captures_from_arrays,
    read_captures,
    write_captures,
)

REFERENCE = (
    Path(__file__).resolve().parents[2] / "shared" / "reference" / "captures_S_clear_fog_4poses.npz"
)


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
