"""Shared pieces of the experiments: test data, output folder, results, figures."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

VAL, TEST = 2_048, 2_048  # the datasets' split: validation first, then test (guided_jax.data.Dataset.split)


def data_dir() -> Path:
    """Where simulated episodes are cached: ``$GUIDED_JAX_DATA`` or ``~/.cache/guided_jax``."""
    return Path(os.environ.get("GUIDED_JAX_DATA", Path.home() / ".cache" / "guided_jax"))


def test_episodes(robot: str, count: int):
    """The first ``count`` test episodes of ``robot`` (a ``Dataset``), as in the training recipes.

    The test split is episodes 2,048 .. 4,095 of ``generate_dataset(robot, ..., seed=0)``; those
    do not depend on how many episodes follow them, so only the first 4,096 are simulated
    (MuJoCo C, a few seconds) and cached.
    """
    from guided_jax.data import Dataset, generate_dataset

    if not 1 <= count <= TEST:
        raise ValueError(f"count must be in 1 .. {TEST}, got {count}")
    path = data_dir() / f"{robot}-first{VAL + TEST}.npz"
    if path.exists():
        data = Dataset.load(path)
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        data = generate_dataset(robot, VAL + TEST, seed=0, backend="mujoco", out=path)
    return data.subset(slice(VAL, VAL + count))


def prepare(out_dir) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return out


def summary(values) -> dict[str, float]:
    values = np.asarray(values, np.float64)
    return {"mean": float(values.mean()), "median": float(np.median(values)), "p95": float(np.quantile(values, 0.95)),
            "max": float(values.max()), "n": int(values.size)}  # fmt: skip


def write_results(out: Path, name: str, results: dict[str, Any], started: float) -> dict[str, Any]:
    results = {"experiment": name, **results, "seconds": round(time.perf_counter() - started, 1)}
    (out / "results.json").write_text(json.dumps(results, indent=1, default=float) + "\n")
    return results


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def generate_many(model, starts, goals, constraints, keys, *, demos=None, batch: int = 64, **options):
    """``gj.generate`` over N problems: vmapped in batches of ``batch`` (``lax.map``), one
    compiled program. ``constraints``: one ``Constraints`` value for all problems, or a stack of
    N (leading axis N). ``options``: ``beam_size``, ``search``, ``temperature``, ``horizon``.
    Returns a ``GenerateResult`` with a leading axis N, as numpy arrays."""
    import jax
    import jax.numpy as jnp

    from guided_jax.decode.generate import generate

    n = len(starts)
    stacked = jax.tree.leaves(constraints)[0].ndim == 2 and jax.tree.leaves(constraints)[0].shape[0] == n
    use_demo = demos is not None
    demos = jnp.zeros((n, 1)) if demos is None else jnp.asarray(demos, jnp.float32)

    def one(args):
        s, g, c, k, demo = args
        return generate(model, s, g, c, key=k, demo=demo if use_demo else None, **options)

    @jax.jit
    def run(starts, goals, cons, keys, demos):
        if not stacked:
            cons = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a))), cons)
        return jax.lax.map(one, (starts, goals, cons, keys, demos), batch_size=min(batch, n))

    out = run(jnp.asarray(starts, jnp.float32), jnp.asarray(goals, jnp.float32), constraints, keys, demos)
    return jax.tree.map(np.asarray, out)
