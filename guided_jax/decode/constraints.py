"""Constraints of guided decoding (paper §II-E) as Equinox pytrees, in physical units.

Users describe a problem with small items — :class:`PositionBounds`, :class:`VelocityBounds`,
:class:`AccelerationBounds`, :class:`ViaPoint`, :class:`SphereObstacles` — and
:meth:`Constraints.combine` turns a list of them into one :class:`Constraints` value of fixed
shapes: bounds of one kind intersect, via points and spheres accumulate (padded to
``max_via`` / ``max_obstacles`` and masked), so one ``Constraints`` value can be
``jax.vmap``-ed over many problems and changed between calls without recompiling. Absent
bounds are ±inf. :meth:`Constraints.create` builds the same value from keyword arguments.

Per generated step the bounds intersect into one interval per dimension (SPEC §3):
position ``x in [p_lo, p_hi]``, velocity ``(x - x_t) / dt in [v_lo, v_hi]`` and acceleration
``(x - 2 x_t + x_{t-1}) / dt² in [a_lo, a_hi]`` all bound the next sample x, so the guided
predictive stays one truncated diagonal Gaussian. Decoding also narrows that interval to the
samples from which the fixed goal stays reachable under the velocity and acceleration bounds
(``generate._goal_reach``), so they hold on the step into the goal. Velocity and
acceleration bounds are per step by default (``dt = 1``, as paper Table I); pass ``dt`` to
give them per second. Inside a ``Constraints`` value they are stored per step.

Every constructor checks its values when they are concrete (not under ``jit``/``vmap``) and
raises ``ValueError`` naming the argument and what is allowed.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

VIA_METHODS = ("bridge", "gaussian")
# Beam-search penalty gamma (m^-2) of a sphere: gamma (r² - d²) must outweigh the log-density a beam
# gives up to leave the model's path (1e5 gives 90 nats for a 1 cm penetration of a 5 cm sphere). With
# the sharper panda-ee of session 27 (0.9 cm reconstruction), beams at 1e5 and 1e6 still went through the
# sphere in a third of the problems (experiments/RESULTS.md, Obstacles).
DEFAULT_OBSTACLE_WEIGHT = 1e7


def _is_concrete(*values) -> bool:
    return not any(isinstance(v, jax.core.Tracer) for v in values)


def _floats(value, name: str) -> Array:
    """``value`` as a float32 array, or a ValueError naming ``name``."""
    if isinstance(value, jax.core.Tracer):
        return value.astype(jnp.float32)
    try:
        array = np.asarray(value)
        if array.dtype == object or not (np.issubdtype(array.dtype, np.number) or array.dtype == bool):
            raise TypeError
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or an array of numbers, got {value!r}") from None
    return jnp.asarray(array, jnp.float32)


def _bound(value, fill: float, name: str) -> Array:
    return jnp.float32(fill) if value is None else _floats(value, name)


def _no_nan(value, name: str) -> None:
    if _is_concrete(value) and np.isnan(np.asarray(value)).any():
        raise ValueError(f"{name} contains NaN; use ±inf for an unbounded side")


def _finite(value, name: str) -> None:
    if _is_concrete(value) and not np.isfinite(np.asarray(value)).all():
        raise ValueError(f"{name} must be finite, got {np.asarray(value).tolist()}")


def _positive(value, name: str) -> None:
    _finite(value, name)
    if _is_concrete(value) and (np.asarray(value) <= 0).any():
        raise ValueError(f"{name} must be positive, got {np.asarray(value).tolist()}")


def _check_interval(lower, upper, name: str) -> None:
    """No NaN, ``lower <= upper``, and neither side empty by itself (lower < inf < ...)."""
    _no_nan(lower, f"{name}.lower")
    _no_nan(upper, f"{name}.upper")
    if not _is_concrete(lower, upper):
        return
    lo, hi = np.broadcast_arrays(np.asarray(lower), np.asarray(upper))
    if (lo > hi).any():
        dims = np.flatnonzero(np.atleast_1d(lo > hi)).tolist()
        raise ValueError(f"{name}: lower > upper in dimensions {dims}; allowed: lower <= upper")
    if (lo == np.inf).any() or (hi == -np.inf).any():
        raise ValueError(f"{name}: lower may not be +inf and upper may not be -inf")


def _per_dimension(value, d: int, name: str) -> np.ndarray:
    """A scalar or (d,) value broadcast to (d,) (numpy, float32)."""
    array = np.asarray(value, np.float32)
    if array.shape not in ((), (d,)):
        raise ValueError(f"{name} has shape {array.shape}; allowed: a scalar or shape ({d},) for {d} dimensions")
    return np.broadcast_to(array, (d,))


# --------------------------------------------------------------------------------------------
# User-facing items (one constraint each)
# --------------------------------------------------------------------------------------------


class PositionBounds(eqx.Module):
    """``lower <= x <= upper`` on every generated sample, per dimension (physical units: m
    for end-effector models, rad for joint models). Scalars or (d,) arrays; ``None`` or ±inf
    leave a side unbounded."""

    lower: Float[Array, "*d"]
    upper: Float[Array, "*d"]

    def __init__(self, lower=None, upper=None):
        self.lower = _bound(lower, -np.inf, "PositionBounds.lower")
        self.upper = _bound(upper, np.inf, "PositionBounds.upper")

    def __check_init__(self):
        _check_interval(self.lower, self.upper, "PositionBounds")


class VelocityBounds(eqx.Module):
    """``lower <= (x_{t+1} - x_t) / dt <= upper`` per dimension. With the default ``dt = 1``
    the bounds are per step (data units per sample, as paper Table I); give ``dt`` (s per
    sample) to state them per second."""

    lower: Float[Array, "*d"]
    upper: Float[Array, "*d"]
    dt: Float[Array, ""]

    def __init__(self, lower=None, upper=None, dt=1.0):
        self.lower = _bound(lower, -np.inf, "VelocityBounds.lower")
        self.upper = _bound(upper, np.inf, "VelocityBounds.upper")
        self.dt = _floats(dt, "VelocityBounds.dt")

    def __check_init__(self):
        _check_interval(self.lower, self.upper, "VelocityBounds")
        _check_dt(self.dt, "VelocityBounds.dt")

    def per_step(self) -> tuple[Array, Array]:
        return self.lower * self.dt, self.upper * self.dt


class AccelerationBounds(eqx.Module):
    """``lower <= (x_{t+1} - 2 x_t + x_{t-1}) / dt² <= upper`` per dimension; per step² with
    the default ``dt = 1``, per s² when ``dt`` (s per sample) is given."""

    lower: Float[Array, "*d"]
    upper: Float[Array, "*d"]
    dt: Float[Array, ""]

    def __init__(self, lower=None, upper=None, dt=1.0):
        self.lower = _bound(lower, -np.inf, "AccelerationBounds.lower")
        self.upper = _bound(upper, np.inf, "AccelerationBounds.upper")
        self.dt = _floats(dt, "AccelerationBounds.dt")

    def __check_init__(self):
        _check_interval(self.lower, self.upper, "AccelerationBounds")
        _check_dt(self.dt, "AccelerationBounds.dt")

    def per_step(self) -> tuple[Array, Array]:
        return self.lower * self.dt**2, self.upper * self.dt**2


def _check_dt(dt, name: str) -> None:
    if jnp.shape(dt) != ():
        raise ValueError(f"{name} must be a scalar, got shape {jnp.shape(dt)}")
    _positive(dt, name)


class ViaPoint(eqx.Module):
    """Pass through ``position`` (d,) (physical units) at sample index ``time`` (0-based;
    1 .. horizon - 2, i.e. strictly between start and goal). ``sigma`` (physical units) is
    sigma_vp of paper §II-E; ``method`` "bridge" (Brownian bridge) or "gaussian" (Gaussian
    likelihood). Both reach the point exactly at its time."""

    time: Int[Array, ""]
    position: Float[Array, " d"]
    sigma: Float[Array, ""]
    method: str = eqx.field(static=True)

    def __init__(self, time, position, sigma=0.01, method: str = "bridge"):
        dtype = time.dtype if hasattr(time, "dtype") else np.asarray(time).dtype
        if not np.issubdtype(dtype, np.integer) or jnp.shape(time) != ():
            raise ValueError(f"ViaPoint.time must be one integer sample index, got {time!r}")
        self.time = jnp.asarray(time, jnp.int32)
        self.position = _floats(position, "ViaPoint.position")
        self.sigma = _floats(sigma, "ViaPoint.sigma")
        self.method = method

    def __check_init__(self):
        if self.method not in VIA_METHODS:
            raise ValueError(f"ViaPoint.method must be one of {', '.join(VIA_METHODS)}; got {self.method!r}")
        if self.position.ndim != 1:
            raise ValueError(f"ViaPoint.position must have shape (d,), got {self.position.shape}")
        _finite(self.position, "ViaPoint.position")
        if self.sigma.shape != ():
            raise ValueError(f"ViaPoint.sigma must be a scalar, got shape {self.sigma.shape}")
        _positive(self.sigma, "ViaPoint.sigma")
        if _is_concrete(self.time) and int(self.time) < 1:
            raise ValueError(f"ViaPoint.time must be >= 1 (time 0 is the start), got {int(self.time)}")


class SphereObstacles(eqx.Module):
    """Spheres the end effector must avoid (world frame, m): ``centers`` (O, 3) or (3,),
    ``radii`` (O,) or a scalar for all. Beam search subtracts the penalty
    ``weight * max(radius² - |ee - center|², 0)`` (gamma of paper §II-E) from its score."""

    centers: Float[Array, "O 3"]
    radii: Float[Array, " O"]
    weight: Float[Array, ""]

    def __init__(self, centers, radii, weight=DEFAULT_OBSTACLE_WEIGHT):
        centers = _floats(centers, "SphereObstacles.centers")
        self.centers = centers[None] if centers.ndim == 1 else centers
        radii = _floats(radii, "SphereObstacles.radii")
        if radii.ndim == 0 and self.centers.ndim == 2:
            radii = jnp.broadcast_to(radii, self.centers.shape[:1])
        self.radii = radii
        self.weight = _floats(weight, "SphereObstacles.weight")

    def __check_init__(self):
        if self.centers.ndim != 2 or self.centers.shape[-1] != 3:
            raise ValueError(f"SphereObstacles.centers must have shape (O, 3) or (3,), got {self.centers.shape}")
        if self.radii.shape != self.centers.shape[:1]:
            raise ValueError(
                f"SphereObstacles.radii has shape {self.radii.shape}; allowed: a scalar or "
                f"({self.centers.shape[0]},), one per center"
            )
        _finite(self.centers, "SphereObstacles.centers")
        _positive(self.radii, "SphereObstacles.radii")
        if self.weight.shape != ():
            raise ValueError(f"SphereObstacles.weight must be a scalar, got shape {self.weight.shape}")
        _finite(self.weight, "SphereObstacles.weight")
        if _is_concrete(self.weight) and float(self.weight) < 0:
            raise ValueError(f"SphereObstacles.weight must be non-negative, got {float(self.weight)}")


ITEM_TYPES = (PositionBounds, VelocityBounds, AccelerationBounds, ViaPoint, SphereObstacles)
_ITEM_NAMES = ", ".join(t.__name__ for t in ITEM_TYPES)


# --------------------------------------------------------------------------------------------
# The combined, fixed-shape value that decoding consumes
# --------------------------------------------------------------------------------------------


class Box(eqx.Module):
    """Per-dimension interval ``[lower, upper]``, shape (d,) each; ±inf where unbounded."""

    lower: Float[Array, " d"]
    upper: Float[Array, " d"]

    def __check_init__(self):
        if jnp.shape(self.lower) != jnp.shape(self.upper):
            raise ValueError(f"Box: lower has shape {jnp.shape(self.lower)}, upper {jnp.shape(self.upper)}")
        _no_nan(self.lower, "Box.lower")
        _no_nan(self.upper, "Box.upper")

    @classmethod
    def make(cls, lower, upper, d: int, name: str) -> "Box":
        lo = _per_dimension(-np.inf if lower is None else lower, d, f"{name} lower")
        hi = _per_dimension(np.inf if upper is None else upper, d, f"{name} upper")
        _check_interval(lo, hi, name)
        return cls(jnp.asarray(lo), jnp.asarray(hi))

    @classmethod
    def unbounded(cls, d: int) -> "Box":
        return cls(jnp.full((d,), -jnp.inf), jnp.full((d,), jnp.inf))


class ViaPoints(eqx.Module):
    """Up to V via points: sample indices ``time`` (0-based), ``position`` (V, d), ``sigma`` (V,)
    in data units, and ``active`` (V,). ``method`` is "bridge" or "gaussian" (paper §II-E)."""

    time: Int[Array, " V"]
    position: Float[Array, "V d"]
    sigma: Float[Array, " V"]
    active: Bool[Array, " V"]
    method: str = eqx.field(static=True, default="bridge")

    def __check_init__(self):
        if self.method not in VIA_METHODS:
            raise ValueError(f"via method must be one of {', '.join(VIA_METHODS)}; got {self.method!r}")
        V = jnp.shape(self.time)[0] if jnp.ndim(self.time) == 1 else None
        if V is None or jnp.shape(self.sigma) != (V,) or jnp.shape(self.active) != (V,):
            raise ValueError(
                f"ViaPoints: time, sigma and active must have one shape (V,); got {jnp.shape(self.time)}, "
                f"{jnp.shape(self.sigma)}, {jnp.shape(self.active)}"
            )
        if jnp.ndim(self.position) != 2 or jnp.shape(self.position)[0] != V:
            raise ValueError(f"ViaPoints.position must have shape ({V}, d), got {jnp.shape(self.position)}")
        if not jnp.issubdtype(jnp.result_type(self.time), jnp.integer):
            raise ValueError(f"ViaPoints.time must be integer sample indices, got dtype {jnp.result_type(self.time)}")
        if not _is_concrete(self.time, self.position, self.sigma, self.active):
            return
        active = np.asarray(self.active, bool)
        _finite(np.asarray(self.position)[active], "via point positions")
        _positive(np.asarray(self.sigma)[active], "via point sigma")
        times = np.asarray(self.time)[active]
        if (times < 1).any():
            raise ValueError(f"via point times must be >= 1 (time 0 is the start), got {times.tolist()}")
        unique, counts = np.unique(times, return_counts=True)
        if (counts > 1).any():
            raise ValueError(f"via point times must be distinct; {unique[counts > 1].tolist()} appear more than once")


SEARCH_MARGIN = 0.10  # the penalty starts 10 % of a radius outside each sphere (benchmarks/RESULTS.md)


class Spheres(eqx.Module):
    """Up to O spheres (end-effector space, m): ``center`` (O, 3), ``radius`` (O,), ``active``
    (O,), and per sphere the penalty weight gamma of the beam-search score (paper §II-E)."""

    center: Float[Array, "O 3"]
    radius: Float[Array, " O"]
    active: Bool[Array, " O"]
    weight: Float[Array, " O"]

    def __check_init__(self):
        n = jnp.shape(self.radius)[0] if jnp.ndim(self.radius) == 1 else None
        if n is None or jnp.shape(self.center) != (n, 3) or jnp.shape(self.active) != (n,):
            raise ValueError(
                f"Spheres: center (O, 3), radius (O,), active (O,) expected; got {jnp.shape(self.center)}, "
                f"{jnp.shape(self.radius)}, {jnp.shape(self.active)}"
            )
        if jnp.shape(self.weight) not in ((), (n,)):
            raise ValueError(f"Spheres.weight must be a scalar or shape ({n},), got {jnp.shape(self.weight)}")
        if not _is_concrete(self.center, self.radius, self.active, self.weight):
            return
        active = np.asarray(self.active, bool)
        _finite(np.asarray(self.center)[active], "obstacle centers")
        _positive(np.asarray(self.radius)[active], "obstacle radii")
        weight = np.broadcast_to(np.asarray(self.weight), active.shape)[active]
        _finite(weight, "obstacle weight")
        if (weight < 0).any():
            raise ValueError(f"obstacle weight must be non-negative, got {weight.tolist()}")

    def penalty(self, point: Float[Array, "*B 3"], previous: Float[Array, "*B 3"] | None = None) -> Float[Array, "*B"]:
        """``sum_o gamma_o * max(r_o² - d_o², 0)`` (0 outside every sphere), where d_o is the
        distance from ``center_o`` to ``point`` (paper §II-E) or, given the ``previous`` sample, to
        the segment ``previous -> point`` (the swept step: a step may not jump through a sphere),
        and r_o is ``radius_o`` grown by ``SEARCH_MARGIN`` (a beam grazing it still clears the
        sphere itself). Any leading shape (broadcasting ``point`` with ``previous``)."""
        return self._penalty(_coordinates(point), None if previous is None else _coordinates(previous))

    def penalty_major(self, point: Float[Array, "3 ..."], previous: Float[Array, "3 ..."]) -> Float[Array, "..."]:
        """:meth:`penalty` of swept steps given coordinate-major, (3, *N) -> (*N), as beam search
        holds its candidates (a trailing axis of 3 slowed XLA's CPU loops 2x)."""
        return self._penalty(list(point), list(previous))

    def near(self, point: Float[Array, "*B 3"], previous: Float[Array, "*B 3"], grow: float) -> Bool[Array, "*B"]:
        """Whether the segment ``previous -> point`` enters some active sphere grown ``grow`` times."""
        depth = self._depth(_coordinates(point), _coordinates(previous), grow)
        return (_lead(self.active, depth.ndim) & (depth > 0)).any(axis=0)

    def _penalty(self, point: list, previous: list | None) -> Array:
        depth = self._depth(point, previous, 1 + SEARCH_MARGIN)
        weight = _lead(jnp.broadcast_to(self.weight, self.radius.shape), depth.ndim)
        return jnp.sum(jnp.where(_lead(self.active, depth.ndim), weight * jnp.maximum(depth, 0.0), 0.0), axis=0)

    def _depth(self, point: list, previous: list | None, grow: float) -> Float[Array, "O ..."]:
        """``(grow r_o)² - d_o²`` (O, *N): d_o from each centre to ``point``, or to the segment
        from ``previous`` (coordinate lists of broadcasting (*N) arrays). The spheres' axis leads,
        so that XLA's CPU loops run along the points, not along O."""
        ndim = 1 + max(jnp.ndim(c) for c in point + (previous or []))
        center = [_lead(c, ndim) for c in _coordinates(self.center)]
        nearest = point if previous is None else _nearest(previous, point, center)
        diff = [n - c for n, c in zip(nearest, center, strict=True)]
        return jnp.square(_lead(self.radius, ndim) * grow) - _dot3(diff, diff)


def _lead(a: Array, ndim: int) -> Array:
    """(O,) -> (O, 1, ..., 1) of ``ndim`` axes: per sphere, against points of any shape."""
    return jnp.expand_dims(a, tuple(range(1, ndim)))


def nearest_on_segment(a: Float[Array, "*B 3"], b: Float[Array, "*B 3"], c: Float[Array, "*B 3"]) -> Array:
    """The point of the segment ``a -> b`` nearest to ``c`` (broadcasting over leading axes)."""
    return jnp.stack(jnp.broadcast_arrays(*_nearest(_coordinates(a), _coordinates(b), _coordinates(c))), axis=-1)


# Points as their three coordinate arrays: XLA's CPU backend fuses the penalty into one loop
# and recomputes whatever feeds a slice of the last axis once per slice, so slicing x, y, z
# out of intermediate (..., 3) arrays multiplied the work (measured: the obstacle penalty of
# vmapped beam search, 4 problems x 25 beams, took 0.95 ms per step; unvmapped 40x less).


def _coordinates(x: Float[Array, "*B 3"]) -> list[Float[Array, "*B"]]:
    return [x[..., 0], x[..., 1], x[..., 2]]


def _nearest(a: list, b: list, c: list) -> list:
    """Coordinates of the point of the segment ``a -> b`` nearest to ``c`` (coordinate lists)."""
    ab = [bi - ai for ai, bi in zip(a, b, strict=True)]
    ac = [ci - ai for ai, ci in zip(a, c, strict=True)]
    t = jnp.clip(_dot3(ac, ab) / jnp.maximum(_dot3(ab, ab), 1e-12), 0.0, 1.0)
    return [ai + t * abi for ai, abi in zip(a, ab, strict=True)]


def _dot3(u: list, v: list) -> Array:
    """The dot product of two coordinate lists as three adds: the same sum as a reduction,
    which XLA's CPU backend runs slowly at this size (~410 µs per beam-25 step, measured)."""
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _count(requested, present: int, name: str) -> int:
    if requested is None:
        return max(present, 1)
    if isinstance(requested, bool) or not isinstance(requested, (int, np.integer)) or requested < 1:
        raise ValueError(f"{name} must be a positive integer or None, got {requested!r}")
    if present > requested:
        raise ValueError(f"{present} items exceed {name}={requested}")
    return int(requested)


def _via_points(times, positions, sigmas, method: str, size: int, d: int) -> ViaPoints:
    n, pad = len(times), size - len(times)
    return ViaPoints(
        time=jnp.asarray(np.concatenate([np.asarray(times, np.int64), np.zeros(pad, np.int64)]).astype(np.int32)),
        position=jnp.asarray(
            np.concatenate([np.asarray(positions, np.float32).reshape(n, d), np.zeros((pad, d))]), jnp.float32
        ),
        sigma=jnp.asarray(np.concatenate([np.asarray(sigmas, np.float32), np.ones(pad)]), jnp.float32),
        active=jnp.asarray(np.arange(size) < n),
        method=method,
    )


def _spheres(centers, radii, weights, size: int) -> Spheres:
    n, pad = len(radii), size - len(radii)
    return Spheres(
        center=jnp.asarray(
            np.concatenate([np.asarray(centers, np.float32).reshape(n, 3), np.zeros((pad, 3))]), jnp.float32
        ),
        radius=jnp.asarray(np.concatenate([np.asarray(radii, np.float32), np.ones(pad)]), jnp.float32),
        active=jnp.asarray(np.arange(size) < n),
        weight=jnp.asarray(np.concatenate([np.asarray(weights, np.float32), np.zeros(pad)]), jnp.float32),
    )


def kinds_present(cons: "Constraints") -> frozenset | None:
    """The kinds of constraint a concrete ``cons`` holds: "bounds" where a position, velocity or
    acceleration bound is finite, "motion bounds" where a velocity or acceleration one is,
    "obstacles" where a sphere is active, "via" where a via point is; None where its values are
    traced."""
    boxes = (cons.position, cons.velocity, cons.acceleration)
    leaves = [cons.obstacles.active, cons.via.active, *(a for box in boxes for a in (box.lower, box.upper))]
    if not _is_concrete(*leaves):
        return None
    finite = [
        bool(np.isfinite(np.asarray(box.lower)).any() | np.isfinite(np.asarray(box.upper)).any()) for box in boxes
    ]
    kinds = {"bounds"} if any(finite) else set()
    kinds |= {"motion bounds"} if finite[1] or finite[2] else set()
    kinds |= {"obstacles"} if bool(np.asarray(cons.obstacles.active).any()) else set()
    kinds |= {"via"} if bool(np.asarray(cons.via.active).any()) else set()
    return frozenset(kinds)


def known_kind(cons: "Constraints", kind: str) -> bool | None:
    """Whether ``cons`` holds ``kind`` (of :func:`kinds_present`) as its program knows: True,
    False, or None (not known: decide at run time)."""
    return None if cons.known is None else kind in cons.known


class Constraints(eqx.Module):
    """All constraints of one problem, of fixed shapes; build with :meth:`combine` (from
    items) or :meth:`create` (from keywords). Velocity and acceleration are stored per step."""

    position: Box
    velocity: Box  # per step (already multiplied by dt)
    acceleration: Box  # per step² (already multiplied by dt²)
    via: ViaPoints
    obstacles: Spheres
    # which kinds are present, where the compiled program knows (``generate`` sets it inside its
    # program from concrete values: see ``kinds_present``); None, not known (checked at run time)
    known: frozenset | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        d = jnp.shape(self.position.lower)
        for name in ("velocity", "acceleration"):
            if jnp.shape(getattr(self, name).lower) != d:
                raise ValueError(f"Constraints: {name} bounds have shape {jnp.shape(getattr(self, name).lower)}, "
                                 f"position bounds {d}")  # fmt: skip
        if jnp.shape(self.via.position)[-1:] != d[-1:]:
            raise ValueError(f"Constraints: via positions have shape {jnp.shape(self.via.position)}, bounds {d}")

    @property
    def dim(self) -> int:
        return int(jnp.shape(self.position.lower)[-1])

    @classmethod
    def combine(
        cls, d: int, items: Sequence, *, max_via: int | None = None, max_obstacles: int | None = None
    ) -> "Constraints":
        """One value from constraint items (any order, any number of each kind).

        Bounds of one kind intersect; via points and spheres accumulate, padded to
        ``max_via`` / ``max_obstacles`` (default: as many as given, at least 1), so values
        built with the same maxima share shapes (one compiled program, ``jax.vmap`` over a
        stack of them). All via points of one value share one ``method``.
        """
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 1:
            raise ValueError(f"d (the model's data dimension) must be a positive integer, got {d!r}")
        if isinstance(items, ITEM_TYPES):
            items = [items]
        if not isinstance(items, (list, tuple)):
            raise ValueError(f"constraints must be a list or tuple of {_ITEM_NAMES}; got {type(items).__name__}")
        boxes = {kind: [np.full(d, -np.inf, np.float32), np.full(d, np.inf, np.float32)] for kind in range(3)}
        via, spheres = [], []
        for i, item in enumerate(items):
            if not isinstance(item, ITEM_TYPES):
                raise ValueError(f"constraints[{i}] is a {type(item).__name__}; allowed: {_ITEM_NAMES}")
            if not _is_concrete(*jax.tree.leaves(item)):
                raise ValueError(
                    "Constraints.combine needs concrete values; combine outside jit/vmap and vmap over "
                    "the resulting Constraints values instead"
                )
            name = f"constraints[{i}] ({type(item).__name__})"
            if isinstance(item, ViaPoint):
                if item.position.shape != (d,):
                    raise ValueError(f"{name}.position has shape {item.position.shape}; allowed: ({d},)")
                via.append(item)
            elif isinstance(item, SphereObstacles):
                spheres.append(item)
            else:
                kind = (PositionBounds, VelocityBounds, AccelerationBounds).index(type(item))
                lower, upper = (item.lower, item.upper) if kind == 0 else item.per_step()
                box = boxes[kind]
                box[0] = np.maximum(box[0], _per_dimension(lower, d, f"{name}.lower"))
                box[1] = np.minimum(box[1], _per_dimension(upper, d, f"{name}.upper"))
        bounds = []
        for kind, label in enumerate(("PositionBounds", "VelocityBounds", "AccelerationBounds")):
            lo, hi = boxes[kind]
            if (lo > hi).any():
                raise ValueError(f"the {label} items have an empty intersection in dimensions "
                                 f"{np.flatnonzero(lo > hi).tolist()}")  # fmt: skip
            bounds.append(Box(jnp.asarray(lo), jnp.asarray(hi)))
        methods = sorted({v.method for v in via})
        if len(methods) > 1:
            raise ValueError(f"via points of one Constraints value must share one method; got {', '.join(methods)}")
        via_points = _via_points(
            [int(v.time) for v in via], [np.asarray(v.position) for v in via], [float(v.sigma) for v in via],
            methods[0] if methods else "bridge", _count(max_via, len(via), "max_via"), d,
        )  # fmt: skip
        centers = [np.asarray(s.centers) for s in spheres]
        radii = [np.asarray(s.radii) for s in spheres]
        weights = [np.full(len(r), float(s.weight), np.float32) for s, r in zip(spheres, radii)]
        n = sum(len(r) for r in radii)
        cat = lambda parts, shape: np.concatenate(parts) if parts else np.zeros(shape, np.float32)  # noqa: E731
        obstacles = _spheres(cat(centers, (0, 3)), cat(radii, (0,)), cat(weights, (0,)),
                             _count(max_obstacles, n, "max_obstacles"))  # fmt: skip
        return cls(*bounds, via_points, obstacles)

    @classmethod
    def create(
        cls,
        d: int,
        *,
        position: tuple | None = None,
        velocity: tuple | None = None,
        acceleration: tuple | None = None,
        dt: float = 1.0,
        via_times=None,
        via_positions=None,
        via_sigma=0.01,
        via_method: str = "bridge",
        max_via: int | None = None,
        obstacle_centers=None,
        obstacle_radii=None,
        obstacle_weight: float = DEFAULT_OBSTACLE_WEIGHT,
        max_obstacles: int | None = None,
    ) -> "Constraints":
        """Bounds as ``(lower, upper)`` pairs (scalars or (d,) arrays, physical units; per
        second when ``dt`` is given), via points as sample indices and (V, d) positions.
        Equals :meth:`combine` of the corresponding items."""
        if not np.isfinite(dt) or not dt > 0:
            raise ValueError(f"dt must be positive and finite, got {dt}")
        if via_method not in VIA_METHODS:
            raise ValueError(f"via_method must be one of {', '.join(VIA_METHODS)}; got {via_method!r}")
        items = []
        for kind, pair in ((PositionBounds, position), (VelocityBounds, velocity), (AccelerationBounds, acceleration)):
            if pair is None:
                continue
            if len(pair) != 2:
                raise ValueError(f"{kind.__name__[:-6].lower()} must be a (lower, upper) pair, got {pair!r}")
            items.append(kind(*pair) if kind is PositionBounds else kind(*pair, dt=dt))
        times = np.zeros((0,), np.int32) if via_times is None else np.atleast_1d(np.asarray(via_times))
        positions = np.zeros((0, d), np.float32) if via_positions is None else np.asarray(via_positions, np.float32)
        if positions.size % d:
            raise ValueError(f"via_positions has shape {positions.shape}; allowed: (V, {d})")
        positions = positions.reshape(-1, d)
        if len(times) != len(positions):
            raise ValueError(f"via_times has {len(times)} entries but via_positions has {len(positions)}")
        if times.size and not np.issubdtype(times.dtype, np.integer):
            raise ValueError(f"via_times must be integer sample indices, got dtype {times.dtype}")
        sigma = np.asarray(via_sigma, np.float32)
        if sigma.shape not in ((), (len(times),)):
            raise ValueError(f"via_sigma has shape {sigma.shape}; allowed: a scalar or ({len(times)},)")
        sigma = np.broadcast_to(sigma, (len(times),))
        if (sigma <= 0).any() or not np.isfinite(sigma).all():
            raise ValueError(f"via_sigma must be positive and finite, got {sigma.tolist()}")
        items += [ViaPoint(t, p, s, via_method) for t, p, s in zip(times, positions, sigma)]
        centers = np.zeros((0, 3), np.float32) if obstacle_centers is None else np.asarray(obstacle_centers, np.float32)
        if centers.size % 3:
            raise ValueError(f"obstacle_centers has shape {centers.shape}; allowed: (O, 3)")
        centers = centers.reshape(-1, 3)
        radii = np.zeros((0,), np.float32) if obstacle_radii is None else np.atleast_1d(np.asarray(obstacle_radii))
        if len(radii) == 1 and len(centers) > 1:
            radii = np.repeat(radii, len(centers))
        if len(radii) != len(centers):
            raise ValueError(f"obstacle_radii has {len(radii)} entries but obstacle_centers has {len(centers)}")
        if not np.isfinite(obstacle_weight) or not obstacle_weight >= 0:
            raise ValueError(f"obstacle_weight must be non-negative and finite, got {obstacle_weight}")
        if len(centers):
            items.append(SphereObstacles(centers, radii, obstacle_weight))
        return cls.combine(d, items, max_via=max_via, max_obstacles=max_obstacles)

    def check(self, d: int, horizon: int | None = None, name: str = "constraints") -> None:
        """Shapes fit a ``d``-dimensional model; via times lie in 1 .. horizon - 2 (values are
        checked only when concrete; under ``jax.vmap`` only shapes)."""
        _check_for(self, d, horizon, name)

    def check_horizon(self, horizon: int) -> None:
        """Via-point times must lie strictly inside the trajectory (1 .. horizon - 2)."""
        _check_times(self.via, horizon)


# Plain functions, not methods: an Equinox method bound per access costs ~50 µs, too much for
# a control loop that checks its constraints every tick.
def _check_for(cons: Constraints, d: int, horizon: int | None, name: str) -> None:
    shape = jnp.shape(cons.position.lower)
    if shape != (d,):
        raise ValueError(f"{name} are for shape {shape} (dimensions); the model has {d}: "
                         f"build them with Constraints.combine({d}, ...)")  # fmt: skip
    via = cons.via
    if horizon is not None and _is_concrete(via.time, via.active):
        _check_times(via, horizon)


def _check_times(via: ViaPoints, horizon: int) -> None:
    times = np.asarray(via.time)[np.asarray(via.active)]
    bad = times[(times < 1) | (times > horizon - 2)]
    if bad.size:
        raise ValueError(f"via point times {bad.tolist()} lie outside 1 .. {horizon - 2} (horizon {horizon})")


@functools.cache
def no_constraints(d: int) -> Constraints:
    """The empty constraint set of a ``d``-dimensional model (cached: an immutable value)."""
    return Constraints.combine(d, [])


def as_constraints(value, d: int, horizon: int | None = None, name: str = "constraints") -> Constraints:
    """``None``, a :class:`Constraints` value, one item or a list/tuple of items -> a checked
    :class:`Constraints` value for a ``d``-dimensional model (and ``horizon``, when given)."""
    if value is None:
        return no_constraints(d)
    if isinstance(value, (list, tuple) + ITEM_TYPES):
        value = Constraints.combine(d, value)
    elif not isinstance(value, Constraints):
        raise ValueError(f"{name} must be None, a Constraints value, or a list of {_ITEM_NAMES}; "
                         f"got {type(value).__name__}")  # fmt: skip
    _check_for(value, d, horizon, name)
    return value
