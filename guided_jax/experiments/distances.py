"""Paper Fig. 2-3: distances of prior samples and posterior reconstructions to the originals.

Panda end-effector (``panda-ee``, L2 in m) and iiwa joint space (``iiwa-joint``, RMSE in
degrees), at ``x_{T-1}`` and averaged over the trajectory, on test trajectories.
"""

from __future__ import annotations

import time

import jax

from guided_jax.experiments.common import prepare, pyplot, summary, test_episodes, write_results
from guided_jax.metrics import trajectory_distances
from guided_jax.pretrained import load_pretrained

CASES = (("panda-ee", "panda", "ee", "m"), ("iiwa-joint", "iiwa", "joint", "deg"))


def run(out_dir, *, quick: bool = False, seed: int = 0, problems: int | None = None) -> dict:
    started = time.perf_counter()
    out = prepare(out_dir)
    count = problems or (128 if quick else 2048)
    plt = pyplot()
    fig, axes = plt.subplots(1, 2 * len(CASES), figsize=(4 * 2 * len(CASES), 3.6))
    results = {}
    for c, (name, robot, space, unit) in enumerate(CASES):
        data = test_episodes(robot, count)
        x = data.ee if space == "ee" else data.joints
        dist = trajectory_distances(load_pretrained(name), x, key=jax.random.key(seed))
        results[name] = {"unit": unit, **{k: summary(v) for k, v in dist.items() if not k.endswith("_traj")}}
        for a, where in enumerate(("last", "mean")):
            ax = axes[2 * c + a]
            ax.boxplot([dist[f"prior_{where}"], dist[f"posterior_{where}"]], showfliers=False)
            ax.set_xticks([1, 2], ["prior", "posterior"])
            ax.set_title(f"{name}: {'at $x_{T-1}$' if where == 'last' else 'over the trajectory'}", fontsize=9)
            ax.set_ylabel(f"distance ({unit})")
    fig.tight_layout()
    fig.savefig(out / "distances.png", dpi=120)
    plt.close(fig)
    return write_results(out, "distances", {"test_trajectories": count, "models": results}, started)
