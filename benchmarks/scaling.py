"""Scaling out: MJX data-generation and training throughput at 1, 2, 4, 8 devices, and efficiency.

    python benchmarks/scaling.py                                   # every count in 1 2 4 8 up to those present
    python benchmarks/scaling.py --devices 1 2 4 --episodes-per-device 16384 --batch-per-device 256
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \\
        python benchmarks/scaling.py --smoke                       # CPU: exercises the code path only

Weak scaling by default: each device gets the same work (``--episodes-per-device`` episodes,
``--batch-per-device`` trajectories per step), so ideal throughput grows with the device count n
and the scaling efficiency is ``throughput(n) / (n * throughput(1))``, throughput(1) being
the one-device mesh. ``--strong`` keeps the global work of the largest n fixed instead.

Rows. ``datagen``: ``MjxSimulator.simulate`` with a ``data`` mesh of n devices (the episodes of
one call split over the mesh; parameter sampling on the host excluded), best of ``--repeat``
after a first call reported apart (compilation); physics steps/s and episodes/s. ``train``:
``make_train_step(..., mesh)`` (batch split over the mesh, parameters replicated, gradients
all-reduced by XLA) on random-walk trajectories (normalised scale), ``--steps`` steps after 3
warm-up steps, dispatched back to back as the training loop does and timed to the last
result; samples (trajectories) per second. The ``no mesh`` rows are the one-device code paths
(``devices=None``), to show what the mesh costs on one device.

With forced host devices on a CPU (``--xla_force_host_platform_device_count``), all "devices"
share the same cores: such figures test the code, they say nothing about scaling.
Writes JSON to ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import guided_jax as gj
from guided_jax import distributed as dist
from guided_jax.data.backend_mjx import MjxSimulator
from guided_jax.data.episodes import EpisodeConfig, sample_episodes, simulation_model
from guided_jax.model import Normalizer, init_model, named_config
from guided_jax.train import TrainConfig, init_multipliers
from guided_jax.train.loop import make_train_step

WARMUP = 3


def _best_of(repeat: int, fn) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def datagen_row(robot, config: EpisodeConfig, n_devices: int | None, episodes: int, repeat: int) -> dict:
    mesh = None if n_devices is None else dist.local_mesh(n_devices)
    simulator = MjxSimulator(simulation_model(robot, config), config, batch=episodes, mesh=mesh)
    params = sample_episodes(robot, config, 0, np.arange(episodes))
    start = time.perf_counter()
    simulator.simulate(params)
    first = time.perf_counter() - start
    seconds = _best_of(repeat, lambda: simulator.simulate(params))
    steps = episodes * config.physics_steps
    return dict(kind="datagen", episodes=episodes, seconds=seconds, first_call_s=first,
                throughput=steps / seconds, unit="physics steps/s", episodes_per_s=episodes / seconds)  # fmt: skip


def train_row(config_name: str, space: str, n_devices: int | None, batch: int, horizon: int, steps: int) -> dict:
    dim = 3 if space == "ee" else 7
    rng = np.random.default_rng(0)
    x = np.cumsum(0.05 * rng.normal(size=(max(4 * batch, 1024), horizon, dim)), axis=1).astype(np.float32)
    model_config = named_config(config_name, dim)
    model = init_model(model_config, space=space, robot="panda", normalizer=Normalizer.fit(x), key=jax.random.key(0))
    cfg = TrainConfig(steps=steps, batch_size=batch).resolved(space)
    mesh = None if n_devices is None else dist.local_mesh(n_devices)
    optimizer, step_fn, vector = make_train_step(cfg, jnp.asarray(x) if mesh is None else x, model, mesh)
    params = vector.flatten(model.cvae)
    state = (params, optimizer.init(params), init_multipliers())
    if mesh is not None:
        state = dist.replicate(state, mesh)

    def run(first: int, count: int):
        nonlocal state
        for step in range(first, first + count):
            *state, metrics = step_fn(*state, jnp.asarray(step) if mesh is None else step)
        jax.block_until_ready((state, metrics))

    start = time.perf_counter()
    run(0, 1)
    first = time.perf_counter() - start
    run(1, WARMUP - 1)
    start = time.perf_counter()
    run(WARMUP, steps)
    seconds = (time.perf_counter() - start) / steps
    return dict(kind="train", batch=batch, seconds=seconds, first_call_s=first, throughput=batch / seconds,
                unit="samples/s", ms_per_step=1e3 * seconds)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", type=int, nargs="+", default=None, help="device counts (default 1 2 4 8 present)")
    parser.add_argument("--robot", default="panda")
    parser.add_argument("--episodes-per-device", type=int, default=16_384)
    parser.add_argument("--horizon", type=int, default=64)
    parser.add_argument("--substeps", type=int, default=5)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--config", default="paper", help="model config of the training rows")
    parser.add_argument("--space", default="ee", choices=("ee", "joint"))
    parser.add_argument("--batch-per-device", type=int, default=256)
    parser.add_argument("--steps", type=int, default=20, help="timed training steps")
    parser.add_argument("--strong", action="store_true", help="fixed global work (of the largest count) instead")
    parser.add_argument("--skip-datagen", action="store_true")
    parser.add_argument("--skip-train", action="store_true")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes (CPU check of the code path)")
    parser.add_argument("--json", default="benchmarks/out/scaling.json")
    args = parser.parse_args()
    if args.smoke:
        args.episodes_per_device, args.horizon, args.substeps, args.repeat = 2, 4, 2, 1
        args.config, args.batch_per_device, args.steps = "tiny", 4, 3

    counts = args.devices or [n for n in (1, 2, 4, 8) if n <= jax.local_device_count()]
    largest = max(counts)
    machine = f"{platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores, " + ", ".join(
        sorted({d.device_kind for d in jax.local_devices()})
    ) + f" x {jax.local_device_count()}, jax {jax.__version__}"  # fmt: skip
    print(machine, "(forced host devices share the CPU: no scaling figures)" if jax.default_backend() == "cpu" else "")
    robot = gj.load_robot(args.robot)
    config = EpisodeConfig(horizon=args.horizon, substeps=args.substeps, via_steps=(1, max(1, args.horizon // 4)))
    rows = []

    def measure(kind: str, n: int | None) -> None:
        share = largest if args.strong else (n or 1)
        if kind == "datagen":
            row = datagen_row(robot, config, n, args.episodes_per_device * share, args.repeat)
        else:
            row = train_row(args.config, args.space, n, args.batch_per_device * share, args.horizon, args.steps)
        row.update(devices=n or 1, mesh=n is not None)
        base = next((r for r in rows if r["kind"] == kind and r["mesh"] and r["devices"] == 1), None)
        if n is not None and base is not None:  # weak or strong, ideal is n times one device's throughput
            row["efficiency"] = row["throughput"] / (n * base["throughput"])
        rows.append(row)
        efficiency = f"{100 * row['efficiency']:6.1f} %" if "efficiency" in row else ""
        print(f"{kind:8s} {'mesh' if n else 'no mesh':7s} {n or 1:2d} dev  {row['seconds']:9.4f} s  "
              f"{row['throughput']:14,.0f} {row['unit']:16s} first call {row['first_call_s']:7.2f} s  {efficiency}",
              flush=True)  # fmt: skip

    for kind in ("datagen", "train"):
        if getattr(args, f"skip_{kind}"):
            continue
        measure(kind, None)
        for n in counts:
            measure(kind, n)

    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(dict(machine=machine, backend=jax.default_backend(), args=vars(args), rows=rows), f, indent=1)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
