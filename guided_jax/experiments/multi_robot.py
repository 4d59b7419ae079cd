"""Paper Fig. 4: multi-robot training (iiwa + UR5e + Sawyer) against single-robot training
(each alone, aggregated), all tested on the unseen Panda, end-effector space (m)."""

from __future__ import annotations

import time

import jax
import numpy as np

from guided_jax.experiments.common import prepare, pyplot, summary, test_episodes, write_results
from guided_jax.metrics import trajectory_distances
from guided_jax.pretrained import load_pretrained

SINGLE = ("iiwa-ee", "ur5e-ee", "sawyer-ee")


def run(out_dir, *, quick: bool = False, seed: int = 0, problems: int | None = None) -> dict:
    started = time.perf_counter()
    out = prepare(out_dir)
    count = problems or (128 if quick else 2048)
    x = test_episodes("panda", count).ee
    key = jax.random.key(seed)
    multi = trajectory_distances(load_pretrained("multi-ee"), x, key=key)
    singles = {name: trajectory_distances(load_pretrained(name), x, key=key) for name in SINGLE}
    keys = ("posterior_last", "posterior_mean", "prior_last", "prior_mean")
    pooled = {k: np.concatenate([s[k] for s in singles.values()]) for k in keys}
    results = {
        "test_robot": "panda",
        "test_trajectories": count,
        "unit": "m",
        "multi": {k: summary(multi[k]) for k in keys},
        "single_aggregated": {k: summary(pooled[k]) for k in keys},
        "single": {name: {k: summary(s[k]) for k in keys} for name, s in singles.items()},
        # > 1: multi-robot training is closer to the Panda test trajectories than single-robot training
        "single_over_multi_mean": {k: float(pooled[k].mean() / multi[k].mean()) for k in keys},
    }
    plt = pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.6))
    for ax, k in zip(axes, keys):
        ax.boxplot([multi[k], pooled[k]], showfliers=False)
        ax.set_xticks([1, 2], ["multi-robot", "single-robot"])
        ax.set_title(k.replace("_", ", ").replace("last", "at $x_{T-1}$").replace("mean", "over trajectory"),
                     fontsize=9)  # fmt: skip
        ax.set_ylabel("distance to Panda test trajectory (m)")
    fig.tight_layout()
    fig.savefig(out / "multi_robot.png", dpi=120)
    plt.close(fig)
    return write_results(out, "multi_robot", results, started)
