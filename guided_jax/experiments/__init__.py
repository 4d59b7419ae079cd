"""The experiments of paper §IV, one module each; ``guided-jax experiment NAME [--quick]``.

Each module has ``run(out_dir, *, quick, seed) -> dict``: it writes PNG figures and a
``results.json`` into ``out_dir`` and returns the results. ``--quick`` runs on a 2-core CPU
in minutes from the shipped pretrained models; without it every figure uses the full test split.
"""

from __future__ import annotations

import importlib

EXPERIMENTS = ("distances", "multi_robot", "position_bound", "velocity_acceleration", "via_points", "obstacles")


def run_experiment(name: str, out_dir, *, quick: bool = False, seed: int = 0, problems: int | None = None) -> dict:
    """Run experiment ``name`` into ``out_dir``; ``problems`` overrides the number of test problems."""
    if name not in EXPERIMENTS:
        raise ValueError(f"experiment must be one of {', '.join(EXPERIMENTS)}; got {name!r}")
    module = importlib.import_module(f"guided_jax.experiments.{name}")
    return module.run(out_dir, quick=quick, seed=seed, problems=problems)
