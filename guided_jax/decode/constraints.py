"""Constraints of guided decoding (paper §II-E) as Equinox pytrees, in physical units.

Every field is an array of fixed shape, so one ``Constraints`` value can be ``jax.vmap``-ed
over many problems; absent bounds are ±inf and absent via points are masked.

Per generated step the bounds intersect into one interval per dimension (SPEC §3):
position ``x in [p_lo, p_hi]``, velocity ``(x - x_t) / dt in [v_lo, v_hi]`` and acceleration
``(x - 2 x_t + x_{t-1}) / dt² in [a_lo, a_hi]`` all bound the next sample x, so the guided
predictive stays one truncated diagonal Gaussian. Velocity and acceleration bounds are per
step by default (``dt = 1``, as paper Table I); pass ``dt`` to give them per second.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

VIA_METHODS = ("bridge", "gaussian")


def _vector(value, d: int, name: str, fill: float) -> jnp.ndarray:
    if value is None:
        return jnp.full((d,), fill, jnp.float32)
    array = jnp.broadcast_to(jnp.asarray(value, jnp.float32), (d,))
    return array


def _check_interval(lower, upper, name: str) -> None:
    lo, hi = np.asarray(lower), np.asarray(upper)
    if np.isnan(lo).any() or np.isnan(hi).any():
        raise ValueError(f"{name}: bounds contain NaN")
    if (lo > hi).any():
        raise ValueError(f"{name}: lower > upper in dimensions {np.flatnonzero(lo > hi).tolist()}")


class Box(eqx.Module):
    """Per-dimension interval ``[lower, upper]``, shape (d,) each; ±inf where unbounded."""

    lower: Float[Array, " d"]
    upper: Float[Array, " d"]

    @classmethod
    def make(cls, lower, upper, d: int, name: str) -> "Box":
        box = cls(_vector(lower, d, name, -np.inf), _vector(upper, d, name, np.inf))
        _check_interval(box.lower, box.upper, name)
        return box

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


class SphereObstacles(eqx.Module):
    """Up to O spheres (end-effector space, m): ``center`` (O, 3), ``radius`` (O,), ``active``
    (O,), and the penalty weight gamma of the beam-search score (paper §II-E)."""

    center: Float[Array, "O 3"]
    radius: Float[Array, " O"]
    active: Bool[Array, " O"]
    weight: Float[Array, ""]

    def penalty(self, point: Float[Array, " 3"]) -> Float[Array, ""]:
        """``gamma * sum_o max(radius_o² - |point - center_o|², 0)`` (0 outside every sphere)."""
        depth = jnp.square(self.radius) - jnp.sum(jnp.square(point - self.center), axis=-1)
        return self.weight * jnp.sum(jnp.where(self.active, jnp.maximum(depth, 0.0), 0.0))


class Constraints(eqx.Module):
    """All constraints of one problem; build with :meth:`create`."""

    position: Box
    velocity: Box  # per step (already multiplied by dt)
    acceleration: Box  # per step² (already multiplied by dt²)
    via: ViaPoints
    obstacles: SphereObstacles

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
        obstacle_weight: float = 1000.0,
        max_obstacles: int | None = None,
    ) -> "Constraints":
        """Bounds as ``(lower, upper)`` pairs (scalars or (d,) arrays, physical units; per
        second when ``dt`` is given), via points as sample indices and (V, d) positions."""
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        if via_method not in VIA_METHODS:
            raise ValueError(f"via_method must be one of {', '.join(VIA_METHODS)}; got {via_method!r}")
        pos = Box.make(*(position or (None, None)), d, "position")
        vel = Box.make(*(velocity or (None, None)), d, "velocity")
        acc = Box.make(*(acceleration or (None, None)), d, "acceleration")
        vel = Box(vel.lower * dt, vel.upper * dt)
        acc = Box(acc.lower * dt**2, acc.upper * dt**2)
        times = np.zeros((0,), np.int32) if via_times is None else np.atleast_1d(np.asarray(via_times))
        positions = np.zeros((0, d), np.float32) if via_positions is None else np.asarray(via_positions, np.float32)
        positions = positions.reshape(-1, d) if positions.size else positions.reshape(0, d)
        if len(times) != len(positions):
            raise ValueError(f"via_times has {len(times)} entries but via_positions has {len(positions)}")
        if not np.isfinite(positions).all():
            raise ValueError("via_positions must be finite")
        if times.size and not np.issubdtype(times.dtype, np.integer):
            raise ValueError(f"via_times must be integer sample indices, got dtype {times.dtype}")
        size = max_via if max_via is not None else max(len(times), 1)
        if len(times) > size:
            raise ValueError(f"{len(times)} via points exceed max_via={size}")
        sigma = np.broadcast_to(np.asarray(via_sigma, np.float32), (len(times),))
        if (sigma <= 0).any():
            raise ValueError("via_sigma must be positive")
        pad = size - len(times)
        via = ViaPoints(
            time=jnp.asarray(np.concatenate([times, np.zeros(pad, times.dtype)]).astype(np.int32)),
            position=jnp.asarray(np.concatenate([positions, np.zeros((pad, d), np.float32)])),
            sigma=jnp.asarray(np.concatenate([sigma, np.ones(pad, np.float32)])),
            active=jnp.asarray(np.arange(size) < len(times)),
            method=via_method,
        )
        centers = np.zeros((0, 3), np.float32) if obstacle_centers is None else np.asarray(obstacle_centers, np.float32)
        centers = centers.reshape(-1, 3) if centers.size else centers.reshape(0, 3)
        radii = (
            np.zeros((0,), np.float32)
            if obstacle_radii is None
            else np.atleast_1d(np.asarray(obstacle_radii, np.float32))
        )
        if len(radii) == 1 and len(centers) > 1:
            radii = np.repeat(radii, len(centers))
        if len(radii) != len(centers):
            raise ValueError(f"obstacle_radii has {len(radii)} entries but obstacle_centers has {len(centers)}")
        if not (np.isfinite(centers).all() and np.isfinite(radii).all()) or (radii <= 0).any():
            raise ValueError("obstacle centers must be finite and radii positive")
        if not obstacle_weight >= 0:
            raise ValueError(f"obstacle_weight must be non-negative, got {obstacle_weight}")
        count = max_obstacles if max_obstacles is not None else max(len(centers), 1)
        if len(centers) > count:
            raise ValueError(f"{len(centers)} obstacles exceed max_obstacles={count}")
        gap = count - len(centers)
        obstacles = SphereObstacles(
            center=jnp.asarray(np.concatenate([centers, np.zeros((gap, 3), np.float32)])),
            radius=jnp.asarray(np.concatenate([radii, np.ones(gap, np.float32)])),
            active=jnp.asarray(np.arange(count) < len(centers)),
            weight=jnp.float32(obstacle_weight),
        )
        return cls(pos, vel, acc, via, obstacles)

    def check_horizon(self, horizon: int) -> None:
        """Via-point times must lie strictly inside the trajectory (1 .. horizon - 2)."""
        times = np.asarray(self.via.time)[np.asarray(self.via.active)]
        bad = times[(times < 1) | (times > horizon - 2)]
        if bad.size:
            raise ValueError(f"via point times {bad.tolist()} lie outside 1 .. {horizon - 2} (horizon {horizon})")
