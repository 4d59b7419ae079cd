"""Paper Fig. 6: a via point by the Brownian bridge, with and without constrained beam search
(beam 5), on posterior samples of Panda end-effector demonstrations (``panda-ee``), against
ProMP conditioning (``movement-primitives``) on the same demonstrations.

Per test problem the via point lies ``OFFSET`` m off the demonstration at sample ``VIA_TIME``,
in a random direction. Figures: the error at the via time, and the mean distance of the whole
trajectory to the demonstration (m). ProMP: a weight distribution learned from ``PROMP_DEMOS``
other demonstrations (validation split) supplies the covariance; its mean is the test
demonstration's own weights; it is conditioned on start, goal and via point (exactly).
"""

from __future__ import annotations

import time

import jax
import numpy as np

from guided_jax.decode.constraints import Constraints
from guided_jax.experiments.common import VAL, generate_many, prepare, pyplot, summary, test_episodes, write_results
from guided_jax.pretrained import load_pretrained

VIA_TIME, OFFSET, SIGMA, BEAMS, PROMP_WEIGHTS, PROMP_DEMOS = 32, 0.05, 0.01, 5, 12, 256


def via_targets(x: np.ndarray, seed: int) -> np.ndarray:
    """(N, 3): each demonstration's sample at VIA_TIME moved OFFSET m in a random direction."""
    direction = np.random.default_rng(seed).normal(size=(len(x), 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    return x[:, VIA_TIME] + OFFSET * direction


def promp_adapt(demos: np.ndarray, x: np.ndarray, via: np.ndarray) -> np.ndarray:
    """ProMP conditioning: (N, T, 3) trajectories through start, via point and goal."""
    from movement_primitives.promp import ProMP

    T = x.shape[1]
    ts = np.linspace(0.0, 1.0, T)
    population = ProMP(n_dims=3, n_weights_per_dim=PROMP_WEIGHTS)
    population.imitate(np.tile(ts, (len(demos), 1)), demos, n_iter=20)
    out = np.empty_like(x)
    exact = 1e-10 * np.eye(3)
    for i, (demo, target) in enumerate(zip(x, via)):
        own = ProMP(n_dims=3, n_weights_per_dim=PROMP_WEIGHTS)
        own.imitate(ts[None], demo[None], n_iter=5)
        p = ProMP(3, PROMP_WEIGHTS).from_weight_distribution(own.weight_mean, population.weight_cov)
        for t, y in ((0.0, demo[0]), (1.0, demo[-1]), (VIA_TIME / (T - 1), target)):
            p = p.condition_position(y, exact, t=t)
        out[i] = p.mean_trajectory(ts)
    return out


def run(out_dir, *, quick: bool = False, seed: int = 0, problems: int | None = None) -> dict:
    started = time.perf_counter()
    out = prepare(out_dir)
    count = problems or (64 if quick else 512)
    model = load_pretrained("panda-ee")
    data = test_episodes("panda", count)
    x = data.ee
    via = via_targets(x, seed)
    starts, goals = x[:, 0], x[:, -1]
    keys = jax.random.split(jax.random.key(seed), count)
    cons = jax.tree.map(lambda *a: np.stack(a), *[
        Constraints.create(3, via_times=[VIA_TIME], via_positions=[v], via_sigma=SIGMA) for v in via
    ])  # fmt: skip
    bridge = generate_many(model, starts, goals, cons, keys, demos=x).trajectory
    cbs = generate_many(model, starts, goals, cons, keys, demos=x, beam_size=BEAMS, search="cbs").trajectory
    promp_demos = _validation_demos(PROMP_DEMOS)
    promp = promp_adapt(promp_demos, x, via)
    methods = {"bridge": bridge, f"bridge + CBS (beam {BEAMS})": cbs, "ProMP": promp}
    results: dict = {"problems": count, "via_time": VIA_TIME, "offset_m": OFFSET, "sigma_m": SIGMA}
    for name, traj in methods.items():
        results[name] = {
            "via_error_m": summary(np.linalg.norm(traj[:, VIA_TIME] - via, axis=-1)),
            "distance_to_demo_m": summary(np.linalg.norm(traj - x, axis=-1).mean(-1)),
            "max_step_m": float(np.linalg.norm(np.diff(traj, axis=1), axis=-1).max()),
        }
    plt = pyplot()
    shown = min(3, count)
    fig, axes = plt.subplots(len(methods), shown, figsize=(4 * shown, 3 * len(methods)), sharex=True, squeeze=False)
    for r, (name, traj) in enumerate(methods.items()):
        for c in range(shown):
            ax = axes[r, c]
            for a, colour in enumerate("rgb"):
                ax.plot(x[c, :, a], color=colour, alpha=0.35)
                ax.plot(traj[c, :, a], color=colour)
                ax.plot(VIA_TIME, via[c, a], "o", color=colour, ms=4)
            ax.set_title(f"{name}, problem {c}", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "via_points.png", dpi=120)
    plt.close(fig)
    return write_results(out, "via_points", results, started)


def _validation_demos(count: int) -> np.ndarray:
    """The first ``count`` validation trajectories (end effector): ProMP's training population."""
    from guided_jax.data import Dataset
    from guided_jax.experiments.common import TEST, data_dir

    test_episodes("panda", 1)  # simulates and caches the first VAL + TEST episodes if needed
    data = Dataset.load(data_dir() / f"panda-first{VAL + TEST}.npz")
    return data.ee[:count]
