"""A CVAE with the normalisation of its data: what ``save_model`` writes and users decode with."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from guided_jax.model.config import ModelConfig
from guided_jax.model.cvae import CVAE

SPACES = ("ee", "joint")


class Normalizer(eqx.Module):
    """Per-dimension affine map ``(x - mean) / scale``; physical units <-> network units."""

    mean: Float[Array, " d"]
    scale: Float[Array, " d"]

    @classmethod
    def fit(cls, x: np.ndarray) -> "Normalizer":
        """From data (N, T, d): mean and std over episodes and time; constant dims get scale 1."""
        flat = np.asarray(x, dtype=np.float64).reshape(-1, x.shape[-1])
        std = flat.std(axis=0)
        return cls(
            jnp.asarray(flat.mean(axis=0), jnp.float32), jnp.asarray(np.where(std > 1e-6, std, 1.0), jnp.float32)
        )

    def encode(self, x: Float[Array, "... d"]) -> Float[Array, "... d"]:
        return (x - self.mean) / self.scale

    def decode(self, u: Float[Array, "... d"]) -> Float[Array, "... d"]:
        return u * self.scale + self.mean


class TrajectoryModel(eqx.Module):
    """A trained CVAE on normalised data plus the map from physical units.

    ``space`` is "ee" (m) or "joint" (rad, padded to 7); ``robot`` names the training robot(s).
    """

    cvae: CVAE
    normalizer: Normalizer
    space: str = eqx.field(static=True)
    robot: str = eqx.field(static=True)

    @property
    def config(self) -> ModelConfig:
        return self.cvae.config


def init_model(
    config: ModelConfig, *, space: str, robot: str, normalizer: Normalizer | None = None, key: PRNGKeyArray
) -> TrajectoryModel:
    if space not in SPACES:
        raise ValueError(f"space must be one of {', '.join(SPACES)}; got {space!r}")
    d = config.data_dim
    normalizer = normalizer or Normalizer(jnp.zeros(d), jnp.ones(d))
    if normalizer.mean.shape != (d,):
        raise ValueError(f"normalizer has {normalizer.mean.shape[0]} dimensions, config.data_dim is {d}")
    return TrajectoryModel(CVAE(config, key=key), normalizer, space, robot)


def skeleton(config: ModelConfig, space: str, robot: str) -> TrajectoryModel:
    """A model of the right structure without computing its initial weights (for loading)."""
    return eqx.filter_eval_shape(lambda: init_model(config, space=space, robot=robot, key=jax.random.key(0)))
