"""Validation metrics: negative ELBO and autoregressive reconstruction error (physical units)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from guided_jax.metrics import posterior_reconstruction
from guided_jax.model.cvae import CVAE
from guided_jax.model.trained import TrajectoryModel
from guided_jax.train.losses import elbo_terms


def greedy_decode(cvae: CVAE, start, goal, z, horizon: int) -> Float[Array, "T d"]:
    """Mean-path decoding by full recomputation of the prefix at every step (normalised).

    The plain reference decoder: O(T) decoder passes over the whole padded token sequence;
    the causal mask keeps the not-yet-written tokens from affecting earlier predictions.
    """
    d = start.shape[-1]
    # positions: 0 holds x_T, p >= 1 holds x_p (1-based samples) at time index p - 1
    tokens = jnp.zeros((horizon, d)).at[0].set(goal).at[1].set(start)
    times = jnp.concatenate([jnp.array([horizon - 1]), jnp.arange(horizon - 1)])

    def step(tokens, p):  # the token at position p predicts x_{p+1}
        mean, _ = cvae.decoder(tokens, times, z)
        return tokens.at[p + 1].set(mean[p]), None

    tokens, _ = jax.lax.scan(step, tokens, jnp.arange(1, horizon - 1))
    return tokens.at[0].set(goal)[jnp.r_[1:horizon, 0]]


@eqx.filter_jit
def validation_terms(cvae: CVAE, x: Float[Array, "B T d"], key) -> tuple[Array, Array]:
    """Mean per-element reconstruction NLL and KL over a batch (normalised data)."""
    keys = jax.random.split(key, x.shape[0])
    rec, kl = jax.vmap(lambda xi, ki: elbo_terms(cvae, xi, key=ki))(x, keys)
    return rec.mean(), kl.mean()


@eqx.filter_jit
def reconstruction_errors(model: TrajectoryModel, x_phys: Float[Array, "B T d"]) -> dict[str, Array]:
    """Posterior-mean reconstructions vs ``x_phys``: L2 distance at ``x_{T-1}`` and averaged
    over the trajectory (m for end-effector data; rad RMSE over joints for joint data)."""
    recon = jax.vmap(lambda xi: posterior_reconstruction(model, xi))(x_phys)
    err = recon - x_phys
    if model.space == "joint":
        dist = jnp.sqrt(jnp.mean(jnp.square(err), axis=-1))  # RMSE over (padded) joints
    else:
        dist = jnp.linalg.norm(err, axis=-1)
    return {"recon_err_last": dist[:, -2].mean(), "recon_err_mean": dist[:, 1:-1].mean()}
