"""The two terms of the (constrained) ELBO, per trajectory, in nats."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from guided_jax.model.cvae import CVAE

LOG_2PI = math.log(2 * math.pi)


def gaussian_nll(x: Float[Array, "..."], mean: Float[Array, "..."], std: Float[Array, "..."]) -> Float[Array, "..."]:
    """Elementwise ``-log N(x; mean, std²)``."""
    return 0.5 * jnp.square((x - mean) / std) + jnp.log(std) + 0.5 * LOG_2PI


def kl_diag_gaussians(mean_q, std_q, mean_p, std_p) -> Float[Array, "..."]:
    """Elementwise ``KL(N(mean_q, std_q²) || N(mean_p, std_p²))``."""
    var_ratio = jnp.square(std_q / std_p)
    return 0.5 * (var_ratio + jnp.square((mean_q - mean_p) / std_p) - 1.0 - jnp.log(var_ratio))


def beta_weighted(nll: Float[Array, "..."], std: Float[Array, "..."], beta: float) -> Array:
    """The mean of ``nll`` whose gradient is that of the beta-NLL (Seitzer et al., ICLR 2022).

    The Gaussian NLL's gradient in the mean is ``(mean - x) / std²``: samples the model finds
    hard (large ``std``) pull the mean least. Weighting each element by ``stop_gradient(std)**(2
    beta)`` (normalised to mean 1 over the elements) moves that towards the squared error's (beta
    1). The value returned is the plain mean NLL, so the reported reconstruction term and its
    constraint threshold keep their meaning; only the gradient changes. ``beta = 0``: the NLL.
    """
    if not beta:
        return nll.mean()
    weight = jax.lax.stop_gradient(jnp.power(std, 2 * beta))
    weighted = (weight * nll).mean() / weight.mean()
    return jax.lax.stop_gradient(nll.mean() - weighted) + weighted


def elbo_terms(
    cvae: CVAE,
    x: Float[Array, "T d"],
    *,
    key: PRNGKeyArray,
    input_noise: float = 0.0,
    nll_beta: float = 0.0,
    rollout_passes: int = 0,
    rollout_mix: float = 1.0,
) -> tuple[Array, Array]:
    """Reconstruction NLL of ``x_2..x_T-1`` and KL(q || p) for one normalised trajectory.

    Both are means per element (per predicted scalar; per latent scalar), so that thresholds
    do not depend on T, d, K or m; multiply by the element counts for the totals.
    ``input_noise`` (normalised units) perturbs the decoder's input samples ``x_2..x_T-2``
    (not its targets, the endpoints or the encoders), so it learns to steer back onto the data
    after its own errors, as it must when decoding autoregressively. ``nll_beta`` reweights the
    reconstruction term's gradient (:func:`beta_weighted`), not its value.

    ``rollout_passes`` > 0: parallel scheduled sampling (Duckworth et al., 2019). Before the
    scored pass, that many teacher-forced passes (no gradient) each replace the decoder's inputs
    ``x_2..x_T-1`` by their predicted means, at each time step with probability ``rollout_mix``
    (else the data), so the scored pass sees a prefix made of the decoder's own predictions, as
    it does when decoding, while its targets stay the data. The same latent sample serves every
    pass; ``input_noise`` is added on top of the last inputs.
    """
    k_z, k_noise = jax.random.split(key)
    mean_q, std_q = cvae.posterior(x)
    mean_p, std_p = cvae.prior(x[0], x[-1], x.shape[0])
    z = mean_q + std_q * jax.random.normal(k_z, mean_q.shape)
    inputs = x
    pass_keys = jax.random.split(jax.random.fold_in(key, 2), rollout_passes) if rollout_passes else ()
    for k_pass in pass_keys:  # without passes, no key is derived: the step traces as before
        predicted = jax.lax.stop_gradient(cvae.teacher_forced(x, z, inputs=inputs)[0])
        use = jax.random.bernoulli(k_pass, rollout_mix, (predicted.shape[0], 1))
        inputs = x.at[1:-1].set(jnp.where(use, predicted, x[1:-1]))
    if input_noise:
        noise = input_noise * jax.random.normal(k_noise, x.shape)
        inputs = inputs + noise.at[0].set(0.0).at[-1].set(0.0)
    mean_x, std_x = cvae.teacher_forced(x, z, inputs=inputs)
    rec = beta_weighted(gaussian_nll(x[1:-1], mean_x, std_x), std_x, nll_beta)
    kl = kl_diag_gaussians(mean_q, std_q, mean_p, std_p).mean()
    return rec, kl
