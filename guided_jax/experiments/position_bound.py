"""Paper Fig. 5: posterior (and prior) samples adapted to a cuboid workspace, Panda
end-effector (``panda-ee``). The cuboid of each problem is the box spanned by its start and
goal, widened by ``MARGIN``: demonstrations that bulge out of it must be bent into it."""

from __future__ import annotations

import time

import jax
import numpy as np

from guided_jax.decode.constraints import Constraints
from guided_jax.experiments.common import generate_many, prepare, pyplot, test_episodes, write_results
from guided_jax.pretrained import load_pretrained

MARGIN = 0.02  # m


def _stack(boxes: list[Constraints]) -> Constraints:
    return jax.tree.map(lambda *a: np.stack(a), *boxes)


def run(out_dir, *, quick: bool = False, seed: int = 0, problems: int | None = None) -> dict:
    started = time.perf_counter()
    out = prepare(out_dir)
    count = problems or (128 if quick else 512)
    model = load_pretrained("panda-ee")
    x = test_episodes("panda", count).ee
    starts, goals = x[:, 0], x[:, -1]
    lower, upper = np.minimum(starts, goals) - MARGIN, np.maximum(starts, goals) + MARGIN
    cons = _stack([Constraints.create(3, position=(lo, hi)) for lo, hi in zip(lower, upper)])
    free = Constraints.create(3)
    keys = jax.random.split(jax.random.key(seed), count)
    demo_outside = ((x < lower[:, None] - 1e-6) | (x > upper[:, None] + 1e-6)).any(-1)  # (N, T)
    results = {"problems": count, "margin_m": MARGIN,
               "demonstrations_leaving_the_cuboid": float(demo_outside.any(-1).mean())}  # fmt: skip
    trajs = {}
    for source, demos in (("posterior", x), ("prior", None)):
        bounded = generate_many(model, starts, goals, cons, keys, demos=demos)
        unbounded = generate_many(model, starts, goals, free, keys, demos=demos)
        t = bounded.trajectory
        inside = ((t >= lower[:, None] - 1e-6) & (t <= upper[:, None] + 1e-6)).all(-1)  # (N, T)
        trajs[source] = (t, unbounded.trajectory)
        results[source] = {
            "fraction_of_steps_inside": float(inside.mean()),
            "fraction_of_trajectories_inside": float(inside.all(-1).mean()),
            "unbounded_fraction_of_trajectories_inside": float(
                ((unbounded.trajectory >= lower[:, None] - 1e-6) & (unbounded.trajectory <= upper[:, None] + 1e-6))
                .all((-1, -2))
                .mean()
            ),
            "feasible": float(bounded.satisfied.feasible.mean()),
            "mean_distance_to_demo_m": float(np.linalg.norm(t - x, axis=-1).mean()),
            "unbounded_mean_distance_to_demo_m": float(np.linalg.norm(unbounded.trajectory - x, axis=-1).mean()),
        }
    plt = pyplot()
    picks = np.flatnonzero(demo_outside.any(-1))[:3]
    picks = picks if len(picks) else np.arange(min(3, count))
    fig, axes = plt.subplots(1, len(picks), figsize=(4.5 * len(picks), 4), subplot_kw={"projection": "3d"})
    for ax, i in zip(np.atleast_1d(axes), picks):
        ax.plot(*x[i].T, color="0.5", label="demonstration")
        ax.plot(*trajs["posterior"][1][i].T, ls=":", label="posterior, unbounded")
        ax.plot(*trajs["posterior"][0][i].T, label="posterior, in the cuboid")
        _draw_box(ax, lower[i], upper[i])
        ax.set_title(f"test problem {i}", fontsize=9)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "position_bound.png", dpi=120)
    plt.close(fig)
    return write_results(out, "position_bound", results, started)


def _draw_box(ax, lo, hi) -> None:
    import itertools

    corners = np.array(list(itertools.product(*zip(lo, hi))))
    for a, b in itertools.combinations(range(8), 2):
        if np.count_nonzero(corners[a] != corners[b]) == 1:
            ax.plot(*np.stack([corners[a], corners[b]]).T, color="r", lw=0.6)
