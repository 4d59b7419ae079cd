"""Paper Fig. 7: beam search (width 25, temperature 2) around spheres placed on the unadapted
path, for prior and posterior samples, Panda end-effector (``panda-ee``), with the success rate
and goal error over many problems.

Per problem, the unadapted trajectory (same latent, beam 1) is generated first; ``SPHERES``
spheres of radius ``RADIUS`` are centred on it at evenly spaced arc lengths. Success: every
generated sample and every segment between consecutive samples stays outside every sphere.
Goal error: distance between the last generated sample x_{T-1} and the goal x_T.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from guided_jax.decode.constraints import Constraints
from guided_jax.experiments.common import generate_many, prepare, pyplot, summary, test_episodes, write_results
from guided_jax.pretrained import load_pretrained

RADIUS, SPHERES, BEAMS, TEMPERATURE = 0.05, 1, 25, 2.0


def sphere_centres(path: np.ndarray, count: int) -> np.ndarray:
    """(count, 3) points on ``path`` (T, 3) at arc-length fractions 1/(count+1), ... ."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=-1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    targets = arc[-1] * np.arange(1, count + 1) / (count + 1)
    return np.stack([np.array([np.interp(t, arc, path[:, a]) for a in range(3)]) for t in targets])


def segment_clearance(path: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Smallest distance from each centre to the polyline ``path`` (T, 3): (count,)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(np.einsum("sd,csd->cs", ab, centres[:, None] - a) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    nearest = a + t[..., None] * ab
    return np.linalg.norm(nearest - centres[:, None], axis=-1).min(-1)


def run(out_dir, *, quick: bool = False, seed: int = 0, problems: int | None = None) -> dict:
    started = time.perf_counter()
    out = prepare(out_dir)
    count = problems or (64 if quick else 512)
    model = load_pretrained("panda-ee")
    x = test_episodes("panda", count).ee
    starts, goals = x[:, 0], x[:, -1]
    keys = jax.random.split(jax.random.key(seed), count)
    free = Constraints.create(3)
    results: dict = {"problems": count, "radius_m": RADIUS, "spheres": SPHERES, "beam_size": BEAMS,
                     "temperature": TEMPERATURE}  # fmt: skip
    shown = {}
    for source, demos in (("posterior", x), ("prior", None)):
        plain = generate_many(model, starts, goals, free, keys, demos=demos).trajectory
        centres = np.stack([sphere_centres(p, SPHERES) for p in plain])  # (N, S, 3)
        cons = jax.tree.map(
            lambda *a: np.stack(a),
            *[Constraints.create(3, obstacle_centers=c, obstacle_radii=RADIUS) for c in centres],
        )
        res = generate_many(model, starts, goals, cons, keys, demos=demos, beam_size=BEAMS, temperature=TEMPERATURE)
        t = res.trajectory
        clearance = np.stack([segment_clearance(p, c) for p, c in zip(t, centres)])  # (N, S)
        sample_clear = np.linalg.norm(t[:, :, None] - centres[:, None], axis=-1).min(1)  # (N, S)
        goal_error = np.linalg.norm(t[:, -2] - goals, axis=-1)
        results[source] = {
            "success_rate_segments": float((clearance >= RADIUS).all(-1).mean()),
            "success_rate_samples": float((sample_clear >= RADIUS).all(-1).mean()),
            "unadapted_collides": float((segment_clearance_all(plain, centres) < RADIUS).any(-1).mean()),
            "goal_error_m": summary(goal_error),
            "goal_error_within_1cm": float((goal_error <= 0.01).mean()),
            "deepest_penetration_m": float(np.maximum(RADIUS - clearance, 0).max()),
        }
        shown[source] = (plain, t, centres)
    plt = pyplot()
    cols = min(3, count)
    fig, axes = plt.subplots(2, cols, figsize=(4.3 * cols, 8), subplot_kw={"projection": "3d"}, squeeze=False)
    for r, source in enumerate(("posterior", "prior")):
        plain, t, centres = shown[source]
        for c in range(cols):
            ax = axes[r, c]
            ax.plot(*plain[c].T, ls=":", color="0.4", label="unadapted")
            ax.plot(*t[c].T, label="beam search")
            for centre in centres[c]:
                _sphere(ax, centre, RADIUS)
            ax.set_title(f"{source} sample, problem {c}", fontsize=9)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "obstacles.png", dpi=120)
    plt.close(fig)
    return write_results(out, "obstacles", results, started)


def segment_clearance_all(paths: np.ndarray, centres: np.ndarray) -> np.ndarray:
    return np.stack([segment_clearance(p, c) for p, c in zip(paths, centres)])


def _sphere(ax, centre, radius) -> None:
    u, v = np.mgrid[0 : 2 * np.pi : 16j, 0 : np.pi : 8j]
    ax.plot_wireframe(centre[0] + radius * np.cos(u) * np.sin(v), centre[1] + radius * np.sin(u) * np.sin(v),
                      centre[2] + radius * np.cos(v), color="r", lw=0.4)  # fmt: skip
