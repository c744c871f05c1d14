"""Weather and lighting conditions of the built-in world, as physical parameters.

Each condition is a frozen dataclass; :mod:`sensopt.sim.render` turns it into pixels.
The defaults are chosen so that every condition changes an 84 x 28 steering crop by a
clearly visible amount (mean absolute pixel change against clear of roughly 0.05-0.25)
and in a different way:

``Clear()``
    Daylight: every material shows its albedo; blue sky.
``Fog(density, airlight)``
    Koschmieder's law along each camera ray: ``c = c0 exp(-density d) + airlight (1 -
    exp(-density d))`` with ``d`` the distance (m) from the camera to the ground point;
    the sky is the airlight. The default 0.03 / m is a meteorological visibility of
    3.912 / 0.03 = 130 m.
``Night(ambient, headlight_power, headlight_spread_deg, retroreflect, ...)``
    Dark ambient light plus two headlights on the car, each a cone along the car's yaw
    tilted down by ``aim_down_deg``, with a Gaussian angular falloff of width
    ``headlight_spread_deg`` and the inverse-square law: ``E = power exp(-(angle /
    spread)^2) / r^2`` per lamp, in units of daylight, ``r`` the distance (m) from the
    lamp to the ground point and ``angle`` its angle off the beam axis. A surface of
    albedo ``a`` then shows ``a (ambient + E)`` (times a warm headlight colour). Paint is
    retro-reflective: it returns ``1 + retroreflect`` times the headlight a diffuse
    surface does, so lane lines stay visible far beyond the lit patch of road.
``LowSun(altitude_deg, azimuth_deg, shadow, tint, ...)``
    A low sun, warm-tinted, and the long shadows of two tree lines that run along the
    road (at ``tree_offsets_m`` from the ego-lane centre, ``tree_height_m`` tall, with
    gaps between trees and clearings). A ground point is in shadow when the ray toward
    the sun passes a tree line lower than the trees there, so the shadows reach
    ``tree_height_m / tan(altitude)`` across the ground: at the default 7 degrees that is
    about 120 m, and long stretches of road lie in shadow wherever the sun is to the
    side of the road and trees stand between it and the road. The crossing with the tree
    line is taken along the road's local direction (that of the nearest route piece),
    the trees are hashed from the station where the sun ray crosses their line, and only
    ground between the two tree lines is shadowed; so the shadow is a fixed world-space
    field (a function of the ground point alone). The trees themselves are not drawn
    (the world is a ground plane). Shadowed ground gets ``shadow`` times a bluish sky
    light; sunlit ground and the distant ground get ``tint``.

:func:`get_condition` builds one by name (``CONDITIONS``) with keyword overrides and
reports an unknown name or parameter as a one-line :class:`ConditionError`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from ..core.errors import SensoptError

__all__ = [
    "CONDITIONS",
    "Clear",
    "ConditionError",
    "Fog",
    "LowSun",
    "Night",
    "get_condition",
]


class ConditionError(SensoptError, ValueError):
    """An unknown condition or parameter, or a parameter out of range (one line)."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


def _number(cond: str, name: str, value, lo=None, hi=None, lo_open=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConditionError(f"{cond}: {name} must be a finite number, got {value!r}")
    v = float(value)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ConditionError(f"{cond}: {name} must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None and v > hi:
        raise ConditionError(f"{cond}: {name} must be <= {hi}, got {v}")
    return v


def _colour(cond: str, name: str, value, hi=1.0) -> tuple:
    try:
        parts = tuple(value)
    except TypeError:
        raise ConditionError(f"{cond}: {name} must be three numbers (r, g, b), got {value!r}") from None
    if len(parts) != 3:
        raise ConditionError(f"{cond}: {name} must be three numbers (r, g, b), got {value!r}")
    return tuple(_number(cond, name, p, 0.0, hi) for p in parts)


def _check(obj, spec: dict) -> None:
    """Normalize every field in place (frozen dataclass): spec maps name -> checker."""
    for name, check in spec.items():
        object.__setattr__(obj, name, check(obj.name, name, getattr(obj, name)))


@dataclass(frozen=True)
class Clear:
    """Daylight, no disturbance."""

    name = "clear"


@dataclass(frozen=True)
class Fog:
    """Homogeneous fog (Koschmieder): extinction ``density`` per metre toward ``airlight``."""

    density: float = 0.03  # 1/m; visibility 3.912 / density = 130 m
    airlight: tuple = (0.80, 0.81, 0.83)  # the colour of the fog (and of the sky in it)

    name = "fog"

    def __post_init__(self):
        _check(self, {
            "density": lambda c, n, v: _number(c, n, v, 0.0),
            "airlight": _colour,
        })


@dataclass(frozen=True)
class Night:
    """Dark ambient light plus the car's two headlights; retro-reflective paint."""

    ambient: float = 0.22  # ambient light (street glow, moon), fraction of daylight
    headlight_power: float = 20.0  # per lamp; E = power / r^2 on the beam axis (daylight = 1)
    headlight_spread_deg: float = 18.0  # Gaussian angular width of each beam
    retroreflect: float = 10.0  # paint returns (1 + retroreflect) x the headlight a diffuse surface does
    aim_down_deg: float = 1.5  # beam axis tilt below horizontal
    lamp_height_m: float = 0.65
    lamp_half_track_m: float = 0.7  # lamps at +-this lateral offset from the car's axis
    lamp_forward_m: float = 0.0  # lamps this far ahead of the car's position (the pose)

    name = "night"

    def __post_init__(self):
        _check(self, {
            "ambient": lambda c, n, v: _number(c, n, v, 0.0, 1.0),
            "headlight_power": lambda c, n, v: _number(c, n, v, 0.0),
            "headlight_spread_deg": lambda c, n, v: _number(c, n, v, 0.0, 90.0, lo_open=True),
            "retroreflect": lambda c, n, v: _number(c, n, v, 0.0),
            "aim_down_deg": lambda c, n, v: _number(c, n, v, -45.0, 45.0),
            "lamp_height_m": lambda c, n, v: _number(c, n, v, 0.0, lo_open=True),
            "lamp_half_track_m": lambda c, n, v: _number(c, n, v, 0.0),
            "lamp_forward_m": lambda c, n, v: _number(c, n, v),
        })


@dataclass(frozen=True)
class LowSun:
    """A low, warm sun and the long shadows of the tree lines beside the road."""

    altitude_deg: float = 7.0  # sun elevation above the horizon
    azimuth_deg: float = 60.0  # direction toward the sun, world frame, counter-clockwise from +x
    shadow: float = 0.35  # light left in shadow (sky light only), fraction of daylight
    tint: tuple = (1.15, 0.97, 0.78)  # colour gain of the low sun on sunlit ground
    tree_height_m: float = 15.0  # mean tree height (individual trees 0.75-1.25 x this)
    tree_offsets_m: tuple = (-9.0, 20.0)  # tree lines, lateral offset u (right, left)

    name = "low_sun"

    def __post_init__(self):
        def offsets(c, n, v):
            try:
                right, left = v
            except (TypeError, ValueError):
                raise ConditionError(f"{c}: {n} must be a pair (right, left), got {v!r}") from None
            right, left = _number(c, n, right, -20.0, 0.0), _number(c, n, left, 0.0, 20.0)
            return (right, left)

        _check(self, {
            "altitude_deg": lambda c, n, v: _number(c, n, v, 0.0, 90.0, lo_open=True),
            "azimuth_deg": lambda c, n, v: _number(c, n, v),
            "shadow": lambda c, n, v: _number(c, n, v, 0.0, 1.0),
            "tint": lambda c, n, v: _colour(c, n, v, hi=2.0),
            "tree_height_m": lambda c, n, v: _number(c, n, v, 0.0),
            "tree_offsets_m": offsets,
        })


_CLASSES = {"clear": Clear, "fog": Fog, "night": Night, "low_sun": LowSun}
CONDITIONS = tuple(_CLASSES)


def get_condition(name: str, **params):
    """The condition ``name`` (one of ``CONDITIONS``) with its defaults overridden by ``params``."""
    cls = _CLASSES.get(name) if isinstance(name, str) else None
    if cls is None:
        raise ConditionError(f"unknown condition {name!r}; available: {', '.join(CONDITIONS)}")
    allowed = [f.name for f in fields(cls)]
    unknown = [k for k in params if k not in allowed]
    if unknown:
        raise ConditionError(
            f"condition {name!r} has no parameter {', '.join(map(repr, unknown))}; "
            f"parameters: {', '.join(allowed) or 'none'}"
        )
    return cls(**params)
