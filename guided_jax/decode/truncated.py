"""Exact sampling of a diagonal Gaussian truncated to a box, by the inverse CDF in log space.

Bounds far in a tail are the normal case here (a decoder that wants to move faster than a
velocity bound puts its mean many standard deviations outside the interval), where the plain
inverse CDF loses all precision. Each interval is first oriented so that it lies mostly on
the negative side, where ``log_ndtr`` is accurate; the quantile is ``ndtri(exp(log p))``,
and in the deep tail (log p <= -30) Newton's method in log space from an asymptotic start, a
fixed number of iterations (jit-friendly, no rejection, no clipping of the distribution).
Draws are ``u = uniform(key, shape)`` then :func:`truncated_from_uniform`, so batched callers
can vmap only the key-to-uniform step and sample the whole batch as one array.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.special import log_ndtr, ndtri
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from guided_jax.decode import threefry

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)

# The normal quantile as one compiled CPU call (``cpu_kernel.ndtri``: jax's ndtri to a few
# float32 ulps, vectorised) rather than XLA's fusion of its three branches. False: off; True: on
# (an error where the kernel cannot be built); None (the default): on CPUs where it builds.
# Read when a program is traced.
CPU_NDTRI: bool | None = None


def _ndtri(p):
    """``ndtri(p)``, by the compiled CPU call where ``CPU_NDTRI`` says so."""
    from guided_jax.decode import cpu_kernel

    if cpu_kernel.switched_on(CPU_NDTRI, "CPU_NDTRI"):
        return cpu_kernel.ndtri(p)
    return ndtri(p)


_NEWTON_STEPS = 6
_DEEP_TAIL = -30.0  # log_p below which ndtri(exp(log_p)) loses accuracy: Newton from an asymptotic start


def _tail_quantile(log_p: Float[Array, "..."]) -> Float[Array, "..."]:
    """x with log Phi(x) = log_p in the deep lower tail (log_p <= -30): Newton's method from
    the asymptotic start log Phi(x) ~ -x²/2 - log(-x) - log sqrt(2 pi)."""
    t = jnp.sqrt(jnp.maximum(-2.0 * log_p, 1.0))
    x = -jnp.sqrt(jnp.maximum(t**2 - 2.0 * jnp.log(t) - 2.0 * _HALF_LOG_2PI, 1e-6))
    for _ in range(_NEWTON_STEPS):
        log_cdf = log_ndtr(x)
        slope = jnp.exp(-0.5 * x**2 - _HALF_LOG_2PI - log_cdf)  # d/dx log Phi(x) = phi / Phi
        x = x - (log_cdf - log_p) / slope
    return x


@jax.custom_jvp
def _quantile(log_p: Float[Array, "..."]) -> Float[Array, "..."]:
    """x with log Phi(x) = log_p (any log_p <= 0), to float32 accuracy.

    Above the deep tail (log_p > -30) ``ndtri(exp(log_p))`` is already as accurate as Newton's
    method (max relative error 3e-7 against float64 for both; tested), so Newton runs only when
    some element is in the deep tail: a ``lax.cond`` over the whole array, which skips it in
    the usual case of bounds that are inactive or near the mean. Under ``jax.vmap`` too the
    cond is over the whole batched array (``_quantile_batched``): vmap's own rule would make it
    a select that always runs Newton (measured: vmapped beam-25 generate 2.6x slower on CPU).
    Differentiable: dx/dlog_p = Phi(x) / phi(x) (a custom batching rule alone has no autodiff).
    """
    return _quantile_any_tail(log_p)


@_quantile.defjvp
def _quantile_jvp(primals, tangents):
    (log_p,), (d_log_p,) = primals, tangents
    x = _quantile(log_p)
    return x, d_log_p * jnp.exp(log_p + 0.5 * x**2 + _HALF_LOG_2PI)  # Phi(x) / phi(x), in logs


@jax.custom_batching.custom_vmap
def _quantile_any_tail(log_p):
    direct = _ndtri(jnp.exp(jnp.maximum(log_p, _DEEP_TAIL)))
    tail = log_p <= _DEEP_TAIL
    newton = lambda x: jnp.where(tail, _tail_quantile(jnp.minimum(log_p, _DEEP_TAIL)), x)  # noqa: E731
    return jax.lax.cond(tail.any(), newton, lambda x: x, direct)


@_quantile_any_tail.def_vmap
def _quantile_batched(axis_size, in_batched, log_p):
    return _quantile_any_tail(log_p), in_batched[0]  # elementwise: the batch is just more elements


class Truncation(NamedTuple):
    """An interval ``[lower, upper]`` of N(0, 1), oriented towards the accurate lower tail
    (``flip``: the interval was mirrored), with ``log Phi`` of its oriented ends: the part of
    a truncated draw that depends on the interval only, shared by every draw from it."""

    flip: Bool[Array, "..."]
    a: Float[Array, "..."]
    b: Float[Array, "..."]
    log_a: Float[Array, "..."]
    log_b: Float[Array, "..."]


def truncation(lower: Float[Array, "..."], upper: Float[Array, "..."]) -> Truncation:
    """:class:`Truncation` of ``[lower, upper]`` (elementwise, broadcasting; lower < upper)."""
    flip = (lower + upper) > 0  # orient each interval towards the accurate (lower) tail
    a = jnp.where(flip, -upper, lower)
    b = jnp.where(flip, -lower, upper)
    return Truncation(flip, a, b, _log_ndtr_of_bound(a), _log_ndtr_of_bound(b))


def _log_ndtr_of_bound(x):
    """log Phi(x), elementwise, with a zero gradient at x = ±inf (an absent bound): autodiff of
    ``log_ndtr`` there gives inf, which times the zero weight it gets downstream is NaN."""
    finite = jnp.isfinite(x)
    return jnp.where(finite, log_ndtr(jnp.where(finite, x, 0.0)), jnp.where(x > 0, 0.0, -jnp.inf))


def truncated_quantile(u: Float[Array, "..."], t: Truncation, *, open_: bool = False) -> Float[Array, "..."]:
    """The N(0, 1) quantile truncated to ``t``'s interval at ``u`` in (0, 1) (elementwise,
    broadcasting ``u`` against ``t``'s fields: many draws from few intervals pay for the
    intervals' ``log_ndtr`` once); ``open_``: every interval known to be (-inf, inf), so
    ``ndtri(u)`` alone (what the rest computes there), and the intervals go unused."""
    if open_:
        return jnp.broadcast_to(_ndtri(u), jnp.broadcast_shapes(jnp.shape(u), jnp.shape(t.a)))
    x = jnp.clip(_interval_quantile(u, t.log_a, t.log_b), t.a, t.b)
    return jnp.where(t.flip, -x, x)


def _log_p(u, log_a, log_b):  # log p, p = Phi(b) * (u + (1 - u) * Phi(a) / Phi(b))
    return log_b + jnp.log(u + (1.0 - u) * jnp.exp(log_a - log_b))


@jax.custom_jvp
def _interval_quantile(u, log_a, log_b):
    """x with log Phi(x) = ``_log_p(u, log_a, log_b)`` (elementwise, broadcasting).

    When every interval is open (``log_a`` all -inf, ``log_b`` all 0: no bound within float32
    reach, the usual beam search without bounds) that is ``ndtri(u)``, computed directly (a
    ``lax.cond`` over the whole array, under ``jax.vmap`` too: see ``_quantile``): the log, exp
    and deep-tail test around it cost more than ndtri itself (beam-25 ``generate`` ~5 % faster
    on this CPU, identical trajectories: benchmarks/RESULTS.md, session 18)."""
    return _interval_quantile_any(u, log_a, log_b)


@_interval_quantile.defjvp
def _interval_quantile_jvp(primals, tangents):
    x = _interval_quantile(*primals)
    log_p, d_log_p = jax.jvp(_log_p, primals, tangents)
    return x, d_log_p * jnp.exp(log_p + 0.5 * x**2 + _HALF_LOG_2PI)  # dx/dlog_p = Phi(x) / phi(x)


@jax.custom_batching.custom_vmap
def _interval_quantile_any(u, log_a, log_b):
    shape = jnp.broadcast_shapes(jnp.shape(u), jnp.shape(log_a), jnp.shape(log_b))
    is_open = jnp.all(log_a == -jnp.inf) & jnp.all(log_b == 0.0)
    open_ = lambda: jnp.broadcast_to(_ndtri(u), shape)  # noqa: E731
    general = lambda: jnp.broadcast_to(_quantile(_log_p(u, log_a, log_b)), shape)  # noqa: E731
    return jax.lax.cond(is_open, open_, general)


@_interval_quantile_any.def_vmap
def _interval_quantile_batched(axis_size, in_batched, *args):
    """Elementwise: the batch is more elements, once each batched argument's leading batch axis
    is aligned with the others (unit axes inserted after it up to the common rank)."""
    rank = max(jnp.ndim(a) - b for a, b in zip(args, in_batched))
    aligned = [a.reshape(a.shape[:1] + (1,) * (rank + 1 - a.ndim) + a.shape[1:]) if b else a
               for a, b in zip(args, in_batched)]  # fmt: skip
    return _interval_quantile_any(*aligned), True


def truncated_from_uniform(
    u: Float[Array, "..."], lower: Float[Array, "..."], upper: Float[Array, "..."]
) -> Float[Array, "..."]:
    """The N(0, 1) quantile truncated to ``[lower, upper]`` at ``u`` in (0, 1) (elementwise,
    broadcasting; lower < upper): samples when ``u`` is uniform."""
    return truncated_quantile(u, truncation(lower, upper))


def uniform(key: PRNGKeyArray, shape) -> Float[Array, "..."]:
    """The uniform draws in [1e-7, 1) that :func:`standard_truncated_normal` uses for ``key``:
    ``jax.random.uniform``'s, by an unrolled hash (``threefry.uniform``: faster on CPU)."""
    return threefry.uniform(key, shape, minval=1e-7, maxval=1.0)


def standard_truncated_normal(
    key: PRNGKeyArray, lower: Float[Array, "..."], upper: Float[Array, "..."]
) -> Float[Array, "..."]:
    """Samples of N(0, 1) truncated to ``[lower, upper]`` (elementwise; lower < upper)."""
    return truncated_from_uniform(uniform(key, jnp.broadcast_shapes(jnp.shape(lower), jnp.shape(upper))), lower, upper)


def truncated_normal(
    key: PRNGKeyArray,
    mean: Float[Array, " d"],
    std: Float[Array, " d"],
    lower: Float[Array, " d"],
    upper: Float[Array, " d"],
) -> Float[Array, " d"]:
    """Sample N(mean, std²) truncated to [lower, upper] per dimension (±inf allowed)."""
    z = standard_truncated_normal(key, (lower - mean) / std, (upper - mean) / std)
    return mean + std * z


def truncated_normal_mean(mean, std, lower, upper):
    """Mean of N(mean, std²) truncated to [lower, upper], stable in the tails."""
    a, b = (lower - mean) / std, (upper - mean) / std
    flip = (a + b) > 0  # as in sampling: work in the lower tail, where log_ndtr is accurate
    a, b = jnp.where(flip, -b, a), jnp.where(flip, -a, b)
    log_a, log_b = _log_ndtr_of_bound(a), _log_ndtr_of_bound(b)
    log_z = log_b + jnp.log1p(-jnp.exp(log_a - log_b))

    def pdf(x):  # phi(x) / Z, 0 at an absent bound (with a zero gradient there, not NaN)
        finite = jnp.isfinite(x)
        return jnp.where(finite, jnp.exp(-0.5 * jnp.where(finite, x, 0.0) ** 2 - _HALF_LOG_2PI - log_z), 0.0)

    m = pdf(a) - pdf(b)
    return mean + std * jnp.where(flip, -m, m)
