"""Overfitting probe: can a decoder variant reproduce a handful of trajectories autoregressively?

    python benchmarks/overfit.py --variant post --steps 1200 --episodes 8
    python benchmarks/overfit.py --variant pre+vel

Trains the tiny config on ``--episodes`` Panda end-effector trajectories (MuJoCo C data, seed
0), validating on the same ones, and prints the training log, the largest teacher-forced
error and the posterior-mean autoregressive (greedy) reconstruction error, in metres.
Variants: ``post`` (the paper's blocks), ``pre`` (pre-norm), ``+vel`` (velocity tokens),
``+goal`` (goal-offset tokens).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
import time

import jax
import jax.numpy as jnp

import guided_jax as gj
from guided_jax.model import tiny_config
from guided_jax.train import TrainConfig, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--variant",
        default="post",
        choices=["post", "pre", "post+vel", "pre+vel", "post+vel+goal", "pre+vel+goal", "post+goal"],
    )
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--input-noise", type=float, default=0.0, help="TrainConfig.input_noise")
    parser.add_argument("--width", type=int, default=16, help="embed_dim (tiny config otherwise)")
    parser.add_argument("--layers", type=int, default=2, help="decoder layers")
    args = parser.parse_args()

    x = gj.generate_dataset("panda", args.episodes, backend="mujoco").ee
    norm, velocity, goal = args.variant.split("+")[0], "+vel" in args.variant, "+goal" in args.variant
    config = dataclasses.replace(tiny_config(3), norm=norm, velocity_tokens=velocity, goal_offset_tokens=goal,
                                 embed_dim=args.width, decoder_layers=args.layers)  # fmt: skip
    out = tempfile.mkdtemp(prefix="overfit-")
    cfg = TrainConfig(
        rec_threshold=-6, steps=args.steps, eval_every=max(args.steps // 4, 1), eval_size=args.episodes,
        batch_size=min(args.episodes, 32), learning_rate=args.lr, input_noise=args.input_noise,
    )  # fmt: skip
    start = time.perf_counter()
    model = train((x, x), space="ee", model_config=config, train_config=cfg, out=out)
    for line in open(f"{out}/log.jsonl"):
        r = json.loads(line)
        print(f"{args.variant} step {r['step']:5d} rec {r['rec']:7.3f} kl {r['kl']:6.3f} "
              f"AR x_T-1 {r['recon_err_last']:.4f} m  AR mean {r['recon_err_mean']:.4f} m")  # fmt: skip
    xn = model.normalizer.encode(jnp.asarray(x))
    z = jax.vmap(model.cvae.posterior)(xn)[0]
    mean = jax.vmap(model.cvae.teacher_forced)(xn, z)[0]
    tf_max = float(jnp.abs(model.normalizer.decode(mean) - x[:, 1:-1]).max())
    print(f"{args.variant}: teacher-forced max error {tf_max:.4f} m, {time.perf_counter() - start:.0f} s")
    shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
