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


def beam_decoding_problem(config, horizon: int, beams: int, seed: int):
    """An input-major untrained decoder of ``config``, its cache after goal and start, and
    random beam tokens (horizon - 2, beams, 3) and parents (horizon - 2, beams) to step with."""
    import jax.numpy as jnp

    from guided_jax.decode.cache import init_cache
    from guided_jax.model.attention import input_major

    keys = jax.random.split(jax.random.key(seed), 4)
    decoder = input_major(init_model(config, space="ee", robot="panda", key=keys[0]).cvae.decoder)
    z = jax.random.normal(keys[1], (config.num_latents, config.latent_dim))
    cache, _, _ = init_cache(decoder, z, jnp.zeros(3), jnp.ones(3), horizon, horizon)
    tokens = jax.random.normal(keys[2], (horizon - 2, beams, 3))
    parents = jax.random.randint(keys[3], (horizon - 2, beams), 0, beams)
    return decoder, cache, tokens, parents
