"""The problem every decoding benchmark times (``decode.py``, ``decode_breakdown.py``,
``profile_ops.py``): an untrained end-effector model (speed does not depend on its weights),
one start and goal (m), three sphere obstacles of radius 5 cm, and goals for the vmapped rows."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from guided_jax.decode import Constraints
from guided_jax.model import init_model, named_config

START, GOAL = (0.3, -0.2, 0.5), (0.5, 0.3, 0.4)
SPHERES = ((0.4, 0.0, 0.45), (0.45, 0.2, 0.4), (0.35, -0.1, 0.5))


def decode_problem(config: str = "compact", width: int | None = None):
    """(model, start (3,), goal (3,), obstacles): ``config`` with ``embed_dim=width`` if given."""
    model_config = named_config(config, 3)
    if width:
        model_config = dataclasses.replace(model_config, embed_dim=width)
    model = init_model(model_config, space="ee", robot="panda", key=jax.random.key(0))
    obstacles = Constraints.create(3, obstacle_centers=[list(c) for c in SPHERES], obstacle_radii=0.05)
    return model, jnp.array(START), jnp.array(GOAL), obstacles


def batch_of_goals(goal, n: int):
    """Keys (n,) and goals (n, 3) around ``goal`` (10 cm spread) for the vmapped rows."""
    return jax.random.split(jax.random.key(3), n), goal + 0.1 * jax.random.normal(jax.random.key(4), (n, 3))
