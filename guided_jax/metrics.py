"""Distances between generated and original trajectories (paper §IV-A, Fig. 2-3).

End-effector data: Euclidean distance per sample (m). Joint data: RMSE over the robot's
joints per sample, in degrees (the paper's Fig. 3); padded joints of 6-DoF arms are left out.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from guided_jax.decode.cache import mean_path
from guided_jax.model.trained import TrajectoryModel


def per_sample_distance(model: TrajectoryModel, generated, original, dof: int | None = None) -> Array:
    """(..., T) distance per sample: m (ee) or degrees RMSE over the first ``dof`` joints."""
    err = generated - original
    if model.space == "joint":
        err = err[..., : dof or err.shape[-1]]
        return jnp.degrees(jnp.sqrt(jnp.mean(jnp.square(err), axis=-1)))
    return jnp.linalg.norm(err, axis=-1)


def posterior_reconstruction(model: TrajectoryModel, x_phys: Float[Array, "T d"]) -> Float[Array, "T d"]:
    """``x_phys`` (physical units) reconstructed: its posterior's mean latent, decoded along the
    mean path (KV-cached); one trajectory (batch with ``jax.vmap`` or ``jax.lax.map``)."""
    norm, cvae = model.normalizer, model.cvae
    u = norm.encode(x_phys)
    z, _ = cvae.posterior(u)
    return norm.decode(mean_path(cvae.decoder, z, u[0], u[-1], x_phys.shape[0]))


@functools.partial(jax.jit, static_argnames=("dof",))
def _distances(model: TrajectoryModel, x_phys, key, cons, dof):
    from guided_jax.decode.generate import generate

    horizon = x_phys.shape[1]

    def prior_sample(xi, k):  # z ~ p(z | x_1, x_T), decoded by sampling (temperature 1)
        return generate(model, xi[0], xi[-1], cons, key=k, horizon=horizon).trajectory

    keys = jax.random.split(key, x_phys.shape[0])
    posterior = jax.lax.map(functools.partial(posterior_reconstruction, model), x_phys, batch_size=256)
    prior = jax.lax.map(lambda a: prior_sample(*a), (x_phys, keys), batch_size=256)
    return posterior, prior


def trajectory_distances(
    model: TrajectoryModel, x_phys: Float[Array, "N T d"], *, key, dof: int | None = None
) -> dict[str, np.ndarray]:
    """Distances of posterior reconstructions and prior samples to ``x_phys`` (physical units).

    Returns (N,) arrays ``{posterior,prior}_{last,mean}``: at ``x_{T-1}`` (the last generated
    sample) and averaged over the generated samples ``x_2 .. x_{T-1}``, plus the trajectories.
    """
    x_phys = jnp.asarray(x_phys, jnp.float32)
    from guided_jax.decode.constraints import Constraints

    posterior, prior = _distances(model, x_phys, key, Constraints.create(model.config.data_dim), dof)
    out: dict[str, np.ndarray] = {"posterior_traj": np.asarray(posterior), "prior_traj": np.asarray(prior)}
    for name, traj in (("posterior", posterior), ("prior", prior)):
        dist = per_sample_distance(model, traj, x_phys, dof)
        out[f"{name}_last"] = np.asarray(dist[:, -2])
        out[f"{name}_mean"] = np.asarray(dist[:, 1:-1].mean(-1))
    return out
