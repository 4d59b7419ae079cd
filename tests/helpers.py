"""Shared test fixtures' building blocks."""

import equinox as eqx
import jax

import guided_jax as gj
from guided_jax.model import Normalizer, init_model, tiny_config


def untrained_ee_model(episodes: int, horizon: int, seed: int):
    """A tiny untrained end-effector model normalised on fresh Panda data, and that data."""
    data = gj.generate_dataset(
        "panda", episodes, seed=seed, backend="mujoco", config=gj.EpisodeConfig(horizon=horizon, via_steps=(2, 6))
    )
    model = init_model(tiny_config(3), space="ee", robot="panda", key=jax.random.key(0))
    return eqx.tree_at(lambda m: m.normalizer, model, Normalizer.fit(data.ee)), data
