"""Training throughput: one optimisation step of our CVAE and of a stock-Equinox reference, side by side.

    python benchmarks/train.py                                  # paper config, batch 256, 20 timed steps
    python benchmarks/train.py --config tiny --batch 32 --steps 5

Rows: ``ours`` is ``guided_jax.model.cvae.CVAE`` (attention as fused einsums over all heads);
``reference`` is ``benchmarks/reference_model.ReferenceCVAE``, the same architecture built from
``eqx.nn.MultiheadAttention`` / ``Linear`` / ``LayerNorm`` / ``MLP`` with ``jax.vmap`` over
positions, holding a copy of our weights (``from_cvae``), so both compute the same function
(``tests/test_reference_model.py``) and their losses agree step by step.

A step is the optimisation of ``guided_jax.train.loop.make_train_step`` on a fixed batch:
``elbo_terms`` vmapped over the trajectories, ``loss = rec * n_rec + kl * n_kl``, forward and
backward, ``optax.radam(5e-4)`` and the parameter update, all in one compiled function (no batch
sampling, mixup or multiplier update). Ours trains one flat parameter vector as the library does
(``make_flat_step``; ``--per-array``: an optimiser state per array, ``make_step``), with the
attention as the library trains (``--fused-kernel auto``: the Pallas kernel on GPUs); the
reference always per array (``eqx.filter_value_and_grad``, ``eqx.apply_updates``). Data are random
normal (already normalised), (batch, horizon, d). Each model runs 3 warm-up steps (the first
compiles), then ``--steps`` timed steps, each ended by ``jax.block_until_ready``; the two
models alternate step by step, so background load falls on both alike. ``ms/step`` is the
median; ``compile s`` is the first call minus the median step. Runs on jax's default device.
Writes JSON to ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from reference_model import count_parameters, from_cvae  # benchmarks/ is on sys.path when run as a script

from guided_jax.model import CVAE, attention, named_config
from guided_jax.train.loop import ParameterVector
from guided_jax.train.losses import elbo_terms

WARMUP = 3


def elbo_loss(cvae, x, key, n_rec: int, n_kl: int):
    """``(rec * n_rec + kl * n_kl, (rec, kl))`` of the batch ``x`` (B, T, d), per-trajectory keys from ``key``."""
    keys = jax.random.split(key, x.shape[0])
    rec, kl = jax.vmap(lambda xi, ki: elbo_terms(cvae, xi, key=ki))(x, keys)
    rec, kl = rec.mean(), kl.mean()
    return rec * n_rec + kl * n_kl, (rec, kl)


def make_step(optimizer: optax.GradientTransformation, n_rec: int, n_kl: int):
    """``(cvae, opt_state, x, key) -> (cvae, opt_state, loss)``, one compiled optimisation step."""

    @eqx.filter_jit
    def step(cvae, opt_state, x, key):
        (loss, _), grads = eqx.filter_value_and_grad(elbo_loss, has_aux=True)(cvae, x, key, n_rec, n_kl)
        updates, opt_state = optimizer.update(grads, opt_state, eqx.filter(cvae, eqx.is_array))
        return eqx.apply_updates(cvae, updates), opt_state, loss

    return step


def make_flat_step(optimizer: optax.GradientTransformation, n_rec: int, n_kl: int, cvae):
    """:func:`make_step` over one flat parameter vector, as ``train/loop.py`` trains
    (``ParameterVector``): ``(step, flat)`` with ``step(flat, opt_state, x, key) -> (flat,
    opt_state, loss)``. The optimiser's update and the parameter addition are then a few kernels
    over 64k floats instead of several per parameter array (~900 ops per step on this CPU)."""
    vector = ParameterVector(cvae)

    @jax.jit
    def step(f, opt_state, x, key):
        loss_of_flat = lambda f: elbo_loss(vector.module(f), x, key, n_rec, n_kl)[0]  # noqa: E731
        loss, grads = jax.value_and_grad(loss_of_flat)(f)
        updates, opt_state = optimizer.update(grads, opt_state, f)
        return f + updates, opt_state, loss

    return step, vector.flatten(cvae)


def cast(tree, dtype):
    return jax.tree.map(lambda a: a.astype(dtype) if eqx.is_inexact_array(a) else a, tree)


def add_attention_options(parser: argparse.ArgumentParser) -> None:
    """--causal-block, --manual-backward, --fused-kernel: how our attention runs (attention.py's switches)."""
    parser.add_argument(
        "--causal-block",
        type=int,
        default=None,
        help="queries per block of our causal attention (default: by backend; 64: one block)",
    )
    parser.add_argument(
        "--manual-backward",
        choices=["auto", "on", "off"],
        default="auto",
        help="our attention's hand-written backward (auto: on CPU only)",
    )
    parser.add_argument("--fused-kernel", choices=["auto", "on", "off"], default="auto",
                        help="our attention as one Pallas kernel per head (auto: on GPUs, as the library)")  # fmt: skip


def apply_attention_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Set attention.py's switches from :func:`add_attention_options`' arguments (read when traced)."""
    if args.causal_block is not None:
        if args.causal_block < 1:
            parser.error("--causal-block must be positive")
        attention.CAUSAL_BLOCK = args.causal_block
    choice = {"auto": None, "on": True, "off": False}
    attention.MANUAL_BACKWARD, attention.FUSED_KERNEL = choice[args.manual_backward], choice[args.fused_kernel]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="paper", choices=["paper", "wide", "tiny"])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--data-dim", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=64, help="samples per trajectory (T)")
    parser.add_argument("--steps", type=int, default=20, help=f"timed steps, after {WARMUP} warm-up steps")
    parser.add_argument("--dtype", default="float32", choices=["float32"])
    parser.add_argument("--seed", type=int, default=0)
    add_attention_options(parser)
    parser.add_argument("--per-array", action="store_true",
                        help="ours with an optimiser state per parameter array (make_step, the library "
                             "before session 14), not one flat vector (make_flat_step, as the library)")  # fmt: skip
    parser.add_argument("--json", default="benchmarks/out/train.json")
    args = parser.parse_args()
    if args.steps < 1 or args.batch < 1:
        parser.error("--steps and --batch must be positive")
    apply_attention_options(parser, args)

    config = named_config(args.config, args.data_dim)
    if not 3 <= args.horizon <= config.max_horizon:
        parser.error(f"--horizon must be in [3, {config.max_horizon}] for this config")
    dtype = jnp.dtype(args.dtype)
    devices = [str(d) for d in jax.devices()]
    machine = {
        "node": platform.node(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "backend": jax.default_backend(),
        "devices": devices,
        "jax": jax.__version__,
        "equinox": eqx.__version__,
        "optax": optax.__version__,
    }
    print(f"machine: {machine['node']} {machine['processor']}, {machine['cpu_count']} cores, "
          f"{', '.join(devices)}, jax {jax.__version__}")  # fmt: skip

    k_model, k_data, k_noise = jax.random.split(jax.random.key(args.seed), 3)
    ours = cast(CVAE(config, key=k_model), dtype)
    models = {"ours": ours, "reference": from_cvae(ours)}
    params = {name: count_parameters(m) for name, m in models.items()}
    print(f"config {args.config}: {config}")
    print("parameters: " + ", ".join(f"{name} {n:,}" for name, n in params.items()))
    if len(set(params.values())) != 1:
        raise SystemExit("parameter counts differ: the models are not the same architecture")

    x = jax.random.normal(k_data, (args.batch, args.horizon, args.data_dim), dtype)
    keys = list(jax.random.split(k_noise, WARMUP + args.steps))  # the same noise for both models
    optimizer = optax.radam(5e-4)
    n_rec, n_kl = (args.horizon - 2) * config.data_dim, config.num_latents * config.latent_dim
    state, step_fns, times, losses = {}, {}, {}, {}
    for name, model in models.items():
        if name == "ours" and not args.per_array:
            step_fns[name], flat = make_flat_step(optimizer, n_rec, n_kl, model)
            state[name] = (flat, optimizer.init(flat))
        else:
            state[name] = (model, optimizer.init(eqx.filter(model, eqx.is_array)))
            step_fns[name] = make_step(optimizer, n_rec, n_kl)  # separate compiled functions
        times[name], losses[name] = [], []

    def run_step(name, i):
        model, opt_state = state[name]
        start = time.perf_counter()
        model, opt_state, loss = jax.block_until_ready(step_fns[name](model, opt_state, x, keys[i]))
        seconds = time.perf_counter() - start
        state[name] = (model, opt_state)
        times[name].append(seconds)
        losses[name].append(float(loss))
        return seconds

    for i in range(WARMUP + args.steps):
        if i == WARMUP:
            print(f"  timing {args.steps} steps of each ...", flush=True)
        for name in models:
            seconds = run_step(name, i)
            if i < WARMUP:
                print(f"  warm-up {i + 1}/{WARMUP} {name:9s} {seconds:8.3f} s  loss {losses[name][-1]:.4f}", flush=True)

    rows = []
    for name in models:
        timed = np.asarray(times[name][WARMUP:])
        median = float(np.median(timed))
        rows.append(dict(
            model=name, params=params[name], first_call_s=times[name][0], compile_s=times[name][0] - median,
            warmup_s=times[name][:WARMUP], median_ms=1e3 * median, min_ms=1e3 * float(timed.min()),
            max_ms=1e3 * float(timed.max()), trajectories_per_s=args.batch / median, step_ms=list(1e3 * timed),
            first_loss=losses[name][0], last_loss=losses[name][-1],
        ))  # fmt: skip
    ratio = rows[0]["trajectories_per_s"] / rows[1]["trajectories_per_s"]
    loss_gap = max(abs(a - b) / max(abs(b), 1e-12) for a, b in zip(losses["ours"], losses["reference"]))

    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as f:
        json.dump({"machine": machine, "args": vars(args), "model_config": config.to_dict(), "warmup_steps": WARMUP,
                   "rows": rows, "ours_over_reference_throughput": ratio,
                   "max_relative_loss_difference": loss_gap}, f, indent=1)  # fmt: skip
    print(f"wrote {args.json}")

    print(f"\n{args.config} config, batch {args.batch} x {args.horizon} x {args.data_dim}, {args.dtype}, "
          f"{jax.default_backend()} ({devices[0]}), median of {args.steps} steps"
          f"{', ours with per-array optimiser state' if args.per_array else ''}, "
          f"fused attention {attention._fused()}")  # fmt: skip
    print(
        f"{'model':10s} {'params':>8s} {'compile s':>10s} {'ms/step':>9s} {'min ms':>8s} {'traj/s':>9s} {'loss':>10s}"
    )
    for r in rows:
        print(f"{r['model']:10s} {r['params']:8,d} {r['compile_s']:10.2f} {r['median_ms']:9.1f} {r['min_ms']:8.1f}"
              f" {r['trajectories_per_s']:9.0f} {r['last_loss']:10.4f}")  # fmt: skip
    print(f"ours / reference throughput: {ratio:.2f}x  (losses agree to {loss_gap:.1e} relative)")


if __name__ == "__main__":
    main()
