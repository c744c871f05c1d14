"""The built-in world's camera, renderer and conditions."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sensopt.captures import area_weights
from sensopt.sim import render as R
from sensopt.sim.conditions import CONDITIONS, Clear, ConditionError, Fog, LowSun, Night, get_condition
from sensopt.sim.render import Camera, CropSpec, render_crop, render_frame
from sensopt.sim.roads import Straight, get_route

HIGHWAY = get_route("highway")
ARTERIAL = get_route("arterial")


def piece_start(route, i):
    return sum(p.length for p in route.pieces[:i])


def pose_at(route, station, cte=0.0, dyaw=0.0):
    x, y, h, _ = route.centre(np.array([station]))
    x, y, h = float(x[0]), float(y[0]), float(h[0])
    return (x - cte * math.sin(h), y + cte * math.cos(h), h + dyaw)


def long_straight(route):
    i = max((j for j, p in enumerate(route.pieces) if isinstance(p, Straight)),
            key=lambda j: route.pieces[j].length)
    return piece_start(route, i), route.pieces[i].length


S0, SL = long_straight(HIGHWAY)
ON_STRAIGHT = pose_at(HIGHWAY, S0 + 0.3 * SL)
# on a straight, on an arc, and off-centre with a yaw error (a piece boundary ahead)
POSES = np.array([
    ON_STRAIGHT,
    pose_at(HIGHWAY, piece_start(HIGHWAY, 1) + 20.0),
    pose_at(HIGHWAY, piece_start(HIGHWAY, 3) - 15.0, cte=0.8, dyaw=0.12),
])


def reference_crop(frame, crop):
    """The full frame cropped to crop.rows and area-downsampled with area_weights."""
    r0, r1 = crop.rows
    W, H = crop.size
    rows = frame[:, r0:r1, :]
    mh = area_weights(rows.shape[1], H)
    mw = area_weights(rows.shape[2], W)
    return np.einsum("hi,cij,wj->chw", mh, rows, mw, optimize=True)


# ------------------------------------------------------------------ conditions


def test_condition_names_and_defaults():
    assert CONDITIONS == ("clear", "fog", "night", "low_sun")
    assert get_condition("clear") == Clear()
    assert get_condition("fog") == Fog()
    assert get_condition("fog", density=0.05).density == 0.05
    assert get_condition("night", ambient=0.1) == Night(ambient=0.1)
    assert get_condition("low_sun", altitude_deg=20.0).altitude_deg == 20.0
    for name in CONDITIONS:
        assert get_condition(name).name == name
    with pytest.raises(Exception):
        Fog().density = 1.0  # frozen


def test_unknown_condition_or_parameter_is_one_line_value_error():
    with pytest.raises(ValueError) as info:
        get_condition("snow")
    msg = str(info.value)
    assert "snow" in msg and "\n" not in msg and "fog" in msg
    with pytest.raises(ValueError) as info:
        get_condition("fog", visibility=100)
    assert "visibility" in str(info.value) and "density" in str(info.value)
    with pytest.raises(ConditionError):
        Fog(density=-1.0)
    with pytest.raises(ConditionError):
        Fog(airlight=(1.0, 0.5))
    with pytest.raises(ConditionError):
        LowSun(altitude_deg=0.0)
    with pytest.raises(ValueError) as info:
        render_crop(HIGHWAY, POSES[:1], "haze")
    assert "haze" in str(info.value)


# ------------------------------------------------------------------ the renderer


def test_shapes_range_and_determinism():
    frame = render_frame(HIGHWAY, ON_STRAIGHT, "clear")
    assert frame.shape == (3, 480, 640) and frame.dtype == np.float64
    for name in CONDITIONS:
        a = render_crop(HIGHWAY, POSES, name)
        b = render_crop(HIGHWAY, POSES, get_condition(name))
        assert a.shape == (3, 3, 28, 84) and a.dtype == np.float64
        assert a.min() >= 0.0 and a.max() <= 1.0
        assert a.tobytes() == b.tobytes()
    f2 = render_frame(HIGHWAY, ON_STRAIGHT, "clear")
    assert frame.tobytes() == f2.tobytes()
    assert 0.0 <= frame.min() and frame.max() <= 1.0
    small = render_frame(HIGHWAY, ON_STRAIGHT, "fog", camera=Camera(width=64, height=48))
    assert small.shape == (3, 48, 64)


@pytest.mark.parametrize("k", [1, 2])
def test_crop_equals_cropped_downsampled_frame(k):
    crops = [CropSpec(size=(84, 28), supersample=k), CropSpec(size=(168, 56), supersample=k)]
    cases = [(p, "clear") for p in POSES] + [(POSES[1], c) for c in ("fog", "night", "low_sun")]
    for pose, cond in cases:
        frame = render_frame(HIGHWAY, pose, cond, supersample=k)
        for crop in crops:
            got = render_crop(HIGHWAY, np.array([pose]), cond, crop)[0]
            want = reference_crop(frame, crop)
            assert np.max(np.abs(got - want)) <= 1e-12, (pose, cond, crop)
            # with the renderer's own downsampling the two are the same bytes
            same = np.clip(R.downsample(frame[:, crop.rows[0]:crop.rows[1]], crop.size), 0.0, 1.0)
            assert got.tobytes() == same.tobytes(), (pose, cond, crop)


def test_crop_equivalence_pitched_camera_with_sky_rows():
    cam = Camera(pitch_deg=6.0, forward_m=1.2, fov_deg=70.0)
    crop = CropSpec(rows=(150, 400), size=(80, 27))  # rows above the horizon, uneven ratio
    for cond in CONDITIONS:
        frame = render_frame(HIGHWAY, POSES[2], cond, camera=cam)
        got = render_crop(HIGHWAY, POSES[2:], cond, crop, camera=cam)[0]
        assert np.max(np.abs(got - reference_crop(frame, crop))) <= 1e-12, cond


def test_crop_batch_equals_single_poses():
    batch = render_crop(ARTERIAL, POSES * 0 + np.array(pose_at(ARTERIAL, 100.0)), "low_sun")
    one = render_crop(ARTERIAL, np.array([pose_at(ARTERIAL, 100.0)]), "low_sun")
    for b in batch:
        assert b.tobytes() == one[0].tobytes()


def test_culling_changes_nothing(monkeypatch):
    """Projecting every pixel onto every piece gives the same frame as the row culling."""
    poses = [tuple(p) for p in POSES] + [pose_at(ARTERIAL, 250.0, cte=-1.0, dyaw=-0.3)]
    routes = [HIGHWAY] * 3 + [ARTERIAL]
    cam = Camera(width=160, height=120)
    culled = [render_frame(r, p, "low_sun", camera=cam) for r, p in zip(routes, poses)]

    def everything(rd, grid, xc, yc, c, s):
        n = len(rd.pieces)
        return np.arange(n), np.ones((n, len(grid.F)), dtype=bool)

    monkeypatch.setattr(R, "_relevant", everything)
    full = [render_frame(r, p, "low_sun", camera=cam) for r, p in zip(routes, poses)]
    for a, b in zip(culled, full):
        assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize("route", [HIGHWAY, ARTERIAL], ids=["highway", "arterial"])
def test_projection_matches_route_project(route):
    rd = R._route_data(route)
    rng = np.random.default_rng(3)
    s = rng.random(5000) * route.length
    x, y, h, _ = route.centre(s)
    u = rng.uniform(-R.BAND + 1, R.BAND - 1, len(s))
    px, py = x - u * np.sin(h), y + u * np.cos(h)
    n = len(rd.pieces)
    d2, lat, st, hc, hs = R._project(rd, np.arange(n), np.ones((n, 1), bool), px[None], py[None], True)
    S, C, H, _ = route.project(px, py)
    ok = d2[0] < R.BAND ** 2
    assert ok.mean() > 0.95
    assert np.max(np.abs(lat[0] - C)[ok]) < 1e-9
    ds = np.abs(st[0] - S)[ok]
    assert np.max(np.minimum(ds, route.length - ds)) < 1e-9
    dh = np.angle(np.exp(1j * (np.arctan2(hs[0], hc[0]) - H)))[ok]
    assert np.max(np.abs(dh)) < 1e-9


def white(frame):
    return frame.min(axis=0) > 0.75


def test_lane_lines_where_the_geometry_says():
    """Straight road, camera on the centreline looking along it: pinhole projection of the
    right edge line (u = -1.75, solid) and the left divider (u = +1.75, 3 m on / 9 m off)."""
    cam = Camera()
    f = cam.focal
    station = S0 + 0.3 * SL
    frame = render_frame(HIGHWAY, ON_STRAIGHT, "clear", camera=cam)
    mask = white(frame)
    cols = np.arange(cam.width) + 0.5
    on_rows = off_rows = 0
    for v in range(272, 480):
        yd = (v + 0.5 - cam.height / 2) / f
        F = cam.height_m / yd  # ground distance of this row
        half = 0.5 * f * 0.15 / F  # half width of a 0.15 m line, px
        for u_line, solid in ((-1.75, True), (1.75, False)):
            centre = cam.width / 2 - f * u_line / F
            win = np.abs(cols - centre) < f * 0.8 / F
            hit = cols[win & mask[v]]
            phase = (station + F) % 12.0
            if solid or 0.2 < phase < 2.8:
                assert len(hit) > 0, (v, u_line)
                assert abs(hit.mean() - centre) <= 0.75, (v, u_line, hit.mean(), centre)
                assert abs(len(hit) - 2 * half) <= 2.0, (v, u_line, len(hit), 2 * half)
                on_rows += not solid
            elif 3.2 < phase < 11.8:
                assert len(hit) == 0, (v, u_line, phase)
                off_rows += 1
    assert on_rows > 10 and off_rows > 10
    # the double yellow centre line left of the divider: yellow = red and green high, blue low
    v = 400
    F = cam.height_m / ((v + 0.5 - cam.height / 2) / f)
    for u_line in (5.25 - 0.12, 5.25 + 0.12):
        c = int(cam.width / 2 - f * u_line / F)
        if c >= 0:
            r, g, b = frame[:, v, c]
            assert r > 0.7 and g > 0.55 and b < 0.3


def crops_along(route, n, name, **kw):
    poses = np.array([pose_at(route, s) for s in np.linspace(0, route.length, n, endpoint=False)])
    return render_crop(route, poses, get_condition(name, **kw)), poses


def test_conditions_differ_from_clear_in_the_intended_range():
    clear, poses = crops_along(HIGHWAY, 12, "clear")
    images = {}
    for name in ("fog", "night", "low_sun"):
        images[name] = render_crop(HIGHWAY, poses, name)
        change = np.abs(images[name] - clear).mean()
        assert 0.05 <= change <= 0.25, (name, change)
    names = list(images)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            assert np.abs(images[names[i]] - images[names[j]]).mean() > 0.05


def test_fog_grows_with_distance():
    clear, poses = crops_along(ARTERIAL, 6, "clear")
    fog = render_crop(ARTERIAL, poses, "fog")
    change = np.abs(fog - clear).mean(axis=(0, 1, 3))  # per crop row, top = far
    assert change[:7].mean() > 1.5 * change[-7:].mean()
    assert np.all(np.diff(change[2:]) < 0.02)  # nearly monotone toward the bottom
    thick = render_crop(ARTERIAL, poses, Fog(density=0.1))
    assert np.abs(thick - clear).mean() > np.abs(fog - clear).mean()
    sky = render_frame(ARTERIAL, tuple(poses[0]), "fog")[:, :100]
    assert np.allclose(sky, np.array(Fog().airlight)[:, None, None])


def test_night_is_dark_but_the_headlights_light_the_road():
    frame_c = render_frame(HIGHWAY, ON_STRAIGHT, "clear")
    frame_n = render_frame(HIGHWAY, ON_STRAIGHT, "night")
    assert frame_n.mean() < 0.7 * frame_c.mean()
    near = (slice(None), slice(420, 470), slice(280, 360))  # asphalt 2-3 m ahead
    assert frame_n[near].mean() >= frame_c[near].mean()
    far = (slice(None), slice(258, 266), slice(300, 330))  # asphalt about 20-25 m ahead
    assert frame_n[far].mean() < 0.5 * frame_c[far].mean()
    off = render_frame(HIGHWAY, ON_STRAIGHT, Night(headlight_power=0.0))
    assert off[near].mean() < 0.5 * frame_n[near].mean()
    # retro-reflective paint: the right edge line 15-25 m ahead outshines the asphalt by far
    mask = white(frame_c)
    rows = slice(259, 272)
    assert frame_n[:, rows][:, mask[rows]].mean() > 3 * frame_n[far].mean()


def test_low_sun_shadows_long_stretches():
    road = (slice(None), slice(None), slice(14, 28), slice(24, 60))  # near road in the crop
    clear, poses = crops_along(HIGHWAY, 24, "clear")
    sun = render_crop(HIGHWAY, poses, "low_sun")
    dark = (sun[road].mean(axis=1) < 0.6 * clear[road].mean(axis=1)).mean(axis=(1, 2))
    assert dark.max() > 0.9  # some poses: the road mostly in shadow
    assert dark.min() < 0.1  # others in the sun
    assert (dark > 0.5).sum() >= 4
    lit = dark < 0.05
    r, b = sun[lit][:, 0].mean() / clear[lit][:, 0].mean(), sun[lit][:, 2].mean() / clear[lit][:, 2].mean()
    assert r > 1.05 and b < 0.9  # warm tint in the sun
    high = render_crop(HIGHWAY, poses, LowSun(altitude_deg=40.0))
    dark_high = (high[road].mean(axis=1) < 0.6 * clear[road].mean(axis=1)).mean()
    assert dark_high < 0.5 * dark.mean()  # shorter shadows under a higher sun


def test_bad_inputs():
    with pytest.raises(ValueError):
        render_crop(HIGHWAY, np.zeros((2, 2)), "clear")
    with pytest.raises(ValueError):
        render_crop(HIGHWAY, np.zeros((1, 3)), "clear", CropSpec(rows=(240, 500)))
    with pytest.raises(ValueError):
        CropSpec(supersample=0)
    with pytest.raises(ValueError):
        Camera(fov_deg=180.0)
    with pytest.raises(ValueError):
        render_frame(HIGHWAY, (0.0, np.nan, 0.0), "clear")
