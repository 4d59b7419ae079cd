"""Exact sampling of a diagonal Gaussian truncated to a box, by the inverse CDF in log space.

Bounds far in a tail are the normal case here (a decoder that wants to move faster than a
velocity bound puts its mean many standard deviations outside the interval), where the plain
inverse CDF loses all precision. Each interval is first oriented so that it lies mostly on
the negative side, where ``log_ndtr`` is accurate; the quantile is solved in log space by
Newton's method from an asymptotic start, a fixed number of iterations (jit-friendly, no
rejection, no clipping of the distribution).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.scipy.special import log_ndtr, ndtri
from jaxtyping import Array, Float, PRNGKeyArray

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
_NEWTON_STEPS = 6


def _log_ndtr_inverse(log_p: Float[Array, "..."]) -> Float[Array, "..."]:
    """x with log Phi(x) = log_p, for log_p <= log(1/2) (the lower half)."""
    direct = ndtri(jnp.exp(jnp.maximum(log_p, -30.0)))
    # Asymptotic start in the deep tail: log Phi(x) ~ -x²/2 - log(-x) - log sqrt(2 pi).
    t = jnp.sqrt(jnp.maximum(-2.0 * log_p, 1.0))
    asymptotic = -jnp.sqrt(jnp.maximum(t**2 - 2.0 * jnp.log(t) - 2.0 * _HALF_LOG_2PI, 1e-6))
    x = jnp.where(log_p > -30.0, direct, asymptotic)
    for _ in range(_NEWTON_STEPS):
        log_cdf = log_ndtr(x)
        slope = jnp.exp(-0.5 * x**2 - _HALF_LOG_2PI - log_cdf)  # d/dx log Phi(x) = phi / Phi
        x = x - (log_cdf - log_p) / slope
    return x


def standard_truncated_normal(
    key: PRNGKeyArray, lower: Float[Array, "..."], upper: Float[Array, "..."]
) -> Float[Array, "..."]:
    """Samples of N(0, 1) truncated to ``[lower, upper]`` (elementwise; lower < upper)."""
    flip = (lower + upper) > 0  # orient each interval towards the accurate (lower) tail
    a = jnp.where(flip, -upper, lower)
    b = jnp.where(flip, -lower, upper)
    u = jax.random.uniform(key, jnp.shape(a), minval=1e-7, maxval=1.0)
    log_a, log_b = log_ndtr(a), log_ndtr(b)
    # p = Phi(b) * (u + (1 - u) * Phi(a) / Phi(b)), in logs
    log_p = log_b + jnp.log(u + (1.0 - u) * jnp.exp(log_a - log_b))
    x = jnp.clip(_log_ndtr_inverse(jnp.minimum(log_p, math.log(0.5))), a, b)
    # log_p > log(1/2) happens only for intervals straddling 0 (oriented); use the plain form
    plain = jnp.clip(ndtri(jnp.exp(log_p)), a, b)
    x = jnp.where(log_p > math.log(0.5), plain, x)
    return jnp.where(flip, -x, x)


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
    log_z = log_ndtr(b) + jnp.log1p(-jnp.exp(log_ndtr(a) - log_ndtr(b)))
    pdf = lambda x: jnp.exp(-0.5 * x**2 - _HALF_LOG_2PI - log_z)  # phi(x) / Z  # noqa: E731
    m = pdf(a) - pdf(b)
    return mean + std * jnp.where(flip, -m, m)
