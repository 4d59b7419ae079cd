"""Paper Table I: maximum per-step velocity and acceleration of prior, posterior and bounded
samples and of the original data, Panda end-effector (``panda-ee``), bounds 0.050 and 0.020
per step (data units: m per sample interval, SPEC §3)."""

from __future__ import annotations

import time

import jax
import numpy as np

from guided_jax.decode.constraints import Constraints
from guided_jax.experiments.common import generate_many, prepare, pyplot, test_episodes, write_results
from guided_jax.pretrained import load_pretrained

VELOCITY, ACCELERATION = 0.050, 0.020


def _peaks(traj: np.ndarray) -> dict[str, float]:
    """Max |per-axis| velocity and acceleration: over generated steps, and including the fixed goal."""
    body = traj[:, :-1]  # x_1 .. x_{T-1}: every step the decoder generated (x_T is the given goal)
    return {
        "max_velocity": float(np.abs(np.diff(body, axis=1)).max()),
        "max_acceleration": float(np.abs(np.diff(body, n=2, axis=1)).max()),
        "max_velocity_to_goal": float(np.abs(np.diff(traj, axis=1)).max()),
        "max_acceleration_to_goal": float(np.abs(np.diff(traj, n=2, axis=1)).max()),
    }


def _within(traj: np.ndarray, n: int, bound: float) -> float:
    """Fraction of generated steps whose |n-th difference| is within the bound on every axis."""
    diffs = np.abs(np.diff(traj[:, :-1], n=n, axis=1)).max(-1)
    return float((diffs <= bound + 1e-6).mean())


def run(out_dir, *, quick: bool = False, seed: int = 0, problems: int | None = None) -> dict:
    started = time.perf_counter()
    out = prepare(out_dir)
    count = problems or (128 if quick else 512)
    model = load_pretrained("panda-ee")
    x = test_episodes("panda", count).ee
    starts, goals = x[:, 0], x[:, -1]
    keys = jax.random.split(jax.random.key(seed), count)
    free = Constraints.create(3)
    bounded = {
        "velocity": Constraints.create(3, velocity=(-VELOCITY, VELOCITY)),
        "acceleration": Constraints.create(3, acceleration=(-ACCELERATION, ACCELERATION)),
    }
    rows: dict[str, dict] = {"original data": _peaks(x)}
    trajs = {}
    for source, demos in (("prior", None), ("posterior", x)):
        res = generate_many(model, starts, goals, free, keys, demos=demos)
        rows[f"{source}, unbounded"] = _peaks(res.trajectory)
        for kind, cons in bounded.items():
            res = generate_many(model, starts, goals, cons, keys, demos=demos)
            trajs[(source, kind)] = res.trajectory
            n, bound = (1, VELOCITY) if kind == "velocity" else (2, ACCELERATION)
            rows[f"{source}, {kind} bound"] = {
                **_peaks(res.trajectory),
                "fraction_of_generated_steps_within": _within(res.trajectory, n, bound),
                "feasible": float(res.satisfied.feasible.mean()),
                "goal_gap_mean": float(np.linalg.norm(res.trajectory[:, -2] - goals, axis=-1).mean()),
            }
    table = {
        "velocity bound": {
            "prior": rows["prior, velocity bound"]["max_velocity"],
            "posterior": rows["posterior, velocity bound"]["max_velocity"],
            "bound": VELOCITY,
            "original data": rows["original data"]["max_velocity"],
        },
        "acceleration bound": {
            "prior": rows["prior, acceleration bound"]["max_acceleration"],
            "posterior": rows["posterior, acceleration bound"]["max_acceleration"],
            "bound": ACCELERATION,
            "original data": rows["original data"]["max_acceleration"],
        },
    }
    plt = pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True)
    for r, kind in enumerate(("velocity", "acceleration")):
        n, bound = (1, VELOCITY) if kind == "velocity" else (2, ACCELERATION)
        traj = trajs[("posterior", kind)][0]
        diffs, original = np.diff(traj[:-1], n=n, axis=0), np.diff(x[0][:-1], n=n, axis=0)
        for a in range(3):
            ax = axes[r, a]
            ax.plot(original[:, a], color="0.6", label="original")
            ax.plot(diffs[:, a], label=f"posterior, {kind} bound")
            ax.axhline(bound, color="r", ls="--", lw=0.8)
            ax.axhline(-bound, color="r", ls="--", lw=0.8)
            ax.set_title(f"{kind} per step, axis {'xyz'[a]}", fontsize=9)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "velocity_acceleration.png", dpi=120)
    plt.close(fig)
    results = {"problems": count, "bounds": {"velocity": VELOCITY, "acceleration": ACCELERATION},
               "table_I": table, "rows": rows}  # fmt: skip
    return write_results(out, "velocity_acceleration", results, started)
