"""Lagrange multipliers of the constrained ELBO, by the exponential method of multipliers.

Constraints (paper appendix): ``rec <= xi_rec`` and ``KL <= xi_kl``. The appendix writes
``lambda_kl <- lambda_kl * exp(eta * (-KL + xi_kl))``, which *shrinks* the multiplier of a
violated constraint. We implement the self-consistent rule (SPEC §3): every multiplier grows
while its constraint is violated, ``lambda_c <- lambda_c * exp(eta * (g_c - xi_c))``, clipped
to ``[lambda_min, lambda_max]``; the loss is ``lambda_rec * rec + lambda_kl * KL``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Float


class Multipliers(NamedTuple):
    """Current ``lambda_rec`` and ``lambda_kl`` (scalars)."""

    rec: Float[Array, ""]
    kl: Float[Array, ""]


def init_multipliers(rec: float = 1.0, kl: float = 1.0) -> Multipliers:
    return Multipliers(jnp.asarray(rec, jnp.float32), jnp.asarray(kl, jnp.float32))


def update_multipliers(
    lam: Multipliers,
    rec: Float[Array, ""],
    kl: Float[Array, ""],
    *,
    rec_threshold: float,
    kl_threshold: float,
    rate: float,
    bounds: tuple[float, float],
) -> Multipliers:
    """One exponential-multiplier step; a constraint above its threshold raises its multiplier."""
    low, high = bounds
    new_rec = jnp.clip(lam.rec * jnp.exp(rate * (rec - rec_threshold)), low, high)
    new_kl = jnp.clip(lam.kl * jnp.exp(rate * (kl - kl_threshold)), low, high)
    return Multipliers(new_rec, new_kl)
