"""Where a model's posterior reconstruction error comes from (issue 3's ≤ 1 cm target).

    python benchmarks/recon_breakdown.py                       # shipped panda-ee, 512 test trajectories
    python benchmarks/recon_breakdown.py --model runs/x/best.gjm --robot panda --count 2048

On the test split (``Dataset.split()``'s default, as the recipes use) of an end-effector model, prints
(cm): the posterior-mean reconstruction error (the model card's measure) and its quantiles; its
mean by time step next to the data's step length; the error with timing removed (distance of
each reconstructed point to the original polyline); the error by path curvature (path length
over chord); the error of episodes with and without a via point, and by how many sample intervals
the via point was the PD target; and the teacher-forced one-step error with the posterior's and the prior's mean
latent, next to the decoder's predictive std.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guided_jax.data import Dataset
from guided_jax.data.episodes import EpisodeConfig, sample_episodes
from guided_jax.metrics import posterior_reconstruction
from guided_jax.model import load_model
from guided_jax.pretrained import load_pretrained
from guided_jax.robots import load_robot


def polyline_distance(points: np.ndarray, path: np.ndarray, samples: int = 20) -> np.ndarray:
    """(T,) distance of each of ``points`` (T, 3) to the polyline through ``path`` (T, 3)."""
    s = np.linspace(0.0, 1.0, samples)[None, :, None]
    dense = (path[:-1, None] * (1 - s) + path[1:, None] * s).reshape(-1, 3)
    return np.min(np.linalg.norm(points[:, None] - dense[None], axis=-1), axis=1)


def via_steps_of(data: Dataset, joints: np.ndarray) -> np.ndarray:
    """(N,) sample intervals with a via point as the PD target (0: none) of the episodes whose
    joint trajectories are ``joints`` (N, T, dof), found by their start among the dataset's
    episode draws (the dataset keeps no episode index; dropped episodes shift the rest)."""
    meta = data.metadata
    config = EpisodeConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["episode_config"].items()})
    draws = sample_episodes(load_robot(data.robot), config, meta["seed"], np.arange(len(data) + meta["dropped"]))
    index = {np.round(start, 4).tobytes(): i for i, start in enumerate(draws.start)}
    found = [index.get(np.round(q.astype(np.float64), 4).tobytes()) for q in joints[:, 0]]
    if None in found:
        raise SystemExit(f"{found.count(None)} test episodes not found among the dataset's draws")
    return draws.via_steps[np.asarray(found)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="panda-ee", help="a pretrained name or a .gjm path")
    parser.add_argument("--robot", default="panda", help="whose test split (data/ROBOT.npz)")
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--count", type=int, default=512, help="test trajectories")
    args = parser.parse_args()

    model = load_model(args.model) if Path(args.model).suffix == ".gjm" else load_pretrained(args.model)
    if model.space != "ee":
        raise SystemExit(f"--model: an end-effector model is needed, {args.model!r} is {model.space}")
    data = Dataset.load(Path(args.data_dir) / f"{args.robot}.npz")
    test_split = data.split()[2]
    test = test_split.ee[: args.count]
    cm = lambda a: np.round(100 * np.asarray(a, np.float64), 2)  # noqa: E731  (m -> cm)

    post = np.asarray(jax.jit(jax.vmap(lambda x: posterior_reconstruction(model, x)))(jnp.asarray(test)))
    err = np.linalg.norm(post - test, axis=-1)  # (N, T)
    per_traj = err[:, 1:-1].mean(-1)
    print(f"posterior reconstruction, {len(test)} trajectories: mean {cm(per_traj.mean())} cm, "
          f"quantiles 10/25/50/75/90/99 % {cm(np.percentile(per_traj, [10, 25, 50, 75, 90, 99]))}")  # fmt: skip
    step = np.linalg.norm(np.diff(test, axis=1), axis=-1)
    print("mean error at steps 0, 4, 8, ...:", cm(err.mean(0)[::4]))
    print("data step length at steps 0, 4, ...:", cm(step.mean(0)[::4]))
    timing_free = np.array([polyline_distance(p, t)[1:-1].mean() for p, t in zip(post, test, strict=True)])
    print(f"timing removed (distance to the original polyline): mean {cm(timing_free.mean())} cm")
    ratio = step.sum(1) / np.maximum(np.linalg.norm(test[:, -1] - test[:, 0], axis=-1), 1e-6)
    for lo, hi in ((1.0, 1.2), (1.2, 1.5), (1.5, np.inf)):
        pick = (ratio >= lo) & (ratio < hi)
        if pick.any():
            error = cm(per_traj[pick].mean())
            print(f"path length / chord in [{lo}, {hi}): {pick.sum()} trajectories, error {error} cm")

    via = via_steps_of(data, test_split.joints[: args.count])
    for name, pick in (("without a via point", via == 0), ("with a via point", via > 0)):
        error, median = cm(per_traj[pick].mean()), cm(np.median(per_traj[pick]))
        print(f"episodes {name}: {pick.sum()}, error {error} cm (median {median})")
    for lo in range(4, int(via.max()) + 1, 4):
        pick = (via >= lo) & (via < lo + 4)
        error = cm(per_traj[pick].mean())
        span = f"{lo}-{min(lo + 3, via.max())}" if lo < via.max() else f"{lo}"
        print(f"  via point the target for {span} intervals: {pick.sum()} episodes, error {error} cm")

    norm, cvae = model.normalizer, model.cvae

    def one_step(x, latent):  # teacher-forced predictions of x_2 .. x_T-1 (physical units)
        u = norm.encode(x)
        z = cvae.posterior(u)[0] if latent == "posterior" else cvae.prior(u[0], u[-1], u.shape[0])[0]
        mean, std = cvae.teacher_forced(u, z)
        return norm.decode(mean), std * norm.scale

    for latent in ("posterior", "prior"):
        mean, std = jax.jit(jax.vmap(lambda x: one_step(x, latent)))(jnp.asarray(test))  # noqa: B023
        tf_err = np.linalg.norm(np.asarray(mean) - test[:, 1:-1], axis=-1)
        print(f"teacher-forced one-step error, {latent} mean latent: mean {cm(tf_err.mean())} cm; "
              f"at steps 0, 4, ...: {cm(tf_err.mean(0)[::4])}")  # fmt: skip
        if latent == "posterior":
            print("  predictive std (norm over d) at steps 0, 4, ...:", cm(np.linalg.norm(std, axis=-1).mean(0)[::4]))


if __name__ == "__main__":
    main()
