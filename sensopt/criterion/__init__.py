"""Certified bounds on the road-averaged deviation, one module per profile class.

* ``endpoint``  (circle): every pose at s = 1, a forward pass;
* ``single``    (square): one strength s for the whole road;
* ``free``      (triangle): any strength per pose, the seed paper's criterion.

Each returns certified lower and upper bounds on mean_p D_p(s_p) over its class, in
steering units, from a :class:`~sensopt.bounds.PiecewiseBounds`.
"""
from dataclasses import dataclass


from .endpoint import endpoint_bounds
from .free import free_bounds
from .single import single_bounds

PROFILE_CLASSES = ("circle", "square", "triangle")


@dataclass(frozen=True)
class Certified:
    lo: float
    hi: float
    at_lo: float | None = None  # where the bound is attained (piece midpoint, square only)
    at_hi: float | None = None
    exact: bool = False


def certified(profile_class: str, bounds) -> Certified:
    if profile_class == "circle":
        return Certified(*endpoint_bounds(bounds), exact=True)
    if profile_class == "square":
        return Certified(*single_bounds(bounds))
    if profile_class == "triangle":
        return Certified(*free_bounds(bounds))
    raise ValueError(f"unknown profile class {profile_class!r}; choose one of {PROFILE_CLASSES}")


__all__ = ["Certified", "PROFILE_CLASSES", "certified", "endpoint_bounds", "free_bounds",
           "single_bounds"]
