"""Data-generation throughput: physics steps/s and episodes/s of both backends, side by side.

    python benchmarks/datagen.py                        # CPU: MuJoCo C (+ bare rollout) at 4096
    python benchmarks/datagen.py --backends mjx mujoco --episodes 4096 16384 --all-robots

Rows: ``bare-rollout`` is ``mujoco.rollout`` on prepared arrays (no episode logic, the floor
our C backend is compared with); ``simulate`` is a backend's episode simulation (sampling of
the episode parameters excluded); ``generate`` is ``generate_dataset`` end to end (sampling,
simulation, stability check, forward kinematics). MJX rows exclude compilation, reported
apart. Writes JSON to ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import mujoco
import numpy as np
from mujoco import rollout

import guided_jax as gj
from guided_jax.data.backend_mjx import BATCH, MjxSimulator
from guided_jax.data.episodes import EpisodeConfig, sample_episodes, simulation_model, targets_per_sample
from guided_jax.data.generate import make_simulator


def _best_of(repeat: int, fn) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def bare_rollout(model, params, config, threads: int, repeat: int) -> float:
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    data = mujoco.MjData(model)
    states = np.empty((len(params), mujoco.mj_stateSize(model, spec)))
    for row, q in zip(states, params.start):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = q
        mujoco.mj_getState(model, data, row, spec)
    control = np.ascontiguousarray(np.repeat(targets_per_sample(params, config), config.substeps, axis=1))
    datas = [mujoco.MjData(model) for _ in range(threads)]
    with rollout.Rollout(nthread=threads) as pool:
        return _best_of(repeat, lambda: pool.rollout(model, datas, states, control))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robot", default="panda")
    parser.add_argument("--episodes", type=int, nargs="+", default=[4096])
    parser.add_argument("--backends", nargs="+", default=["mujoco"], choices=["mujoco", "mjx"])
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--all-robots", action="store_true", help="also time 6 x 24,576 episodes end to end")
    parser.add_argument("--json", default="benchmarks/out/datagen.json")
    args = parser.parse_args()

    robot = gj.load_robot(args.robot)
    config = EpisodeConfig()
    model = simulation_model(robot, config)
    machine = f"{platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores, " + ", ".join(
        str(d) for d in jax.devices()
    )
    rows = []

    def record(backend, kind, n, seconds, **extra):
        steps = n * config.physics_steps
        rows.append(dict(backend=backend, kind=kind, episodes=n, seconds=seconds,
                         steps_per_s=steps / seconds, episodes_per_s=n / seconds, **extra))  # fmt: skip
        print(f"{backend:7s} {kind:15s} {n:7d} ep  {seconds:8.3f} s  {steps / seconds / 1e6:8.3f} M steps/s"
              f"  {n / seconds:10.0f} ep/s", flush=True)  # fmt: skip

    print(f"robot {robot.name}, {config.physics_steps} physics steps per episode, machine: {machine}")
    for n in args.episodes:
        params = sample_episodes(robot, config, 0, np.arange(n))
        for backend in args.backends:
            if backend == "mujoco":
                record("mujoco", "bare-rollout", n, bare_rollout(model, params, config, args.threads, args.repeat))
            sim = make_simulator(backend, model, config, args.threads)
            start = time.perf_counter()
            sim.simulate(params)  # warm-up; compiles MJX
            first = time.perf_counter() - start
            record(backend, "simulate", n, _best_of(args.repeat, lambda: sim.simulate(params)), first_call_s=first)
            sim.__exit__(None, None, None)
            if backend == "mjx" and n > BATCH:  # for scale: the whole request in one compiled call
                sim = MjxSimulator(model, config, batch=n)
                start = time.perf_counter()
                sim.simulate(params)
                first = time.perf_counter() - start
                seconds = _best_of(args.repeat, lambda: sim.simulate(params))
                record("mjx", f"simulate-b{n}", n, seconds, first_call_s=first)
            seconds = _best_of(1, lambda: gj.generate_dataset(robot, n, backend=backend, threads=args.threads))
            record(backend, "generate", n, seconds)
    if args.all_robots:
        for backend in args.backends:
            start = time.perf_counter()
            for name in gj.ROBOT_NAMES:
                gj.generate_dataset(name, 24_576, backend=backend, threads=args.threads)
            seconds = time.perf_counter() - start
            print(f"{backend}: all six robots x 24,576 episodes end to end (compilation included): {seconds:.1f} s")
            rows.append(dict(backend=backend, kind="six-robots-24576", episodes=6 * 24_576, seconds=seconds))
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as f:
        json.dump({"machine": machine, "robot": robot.name, "jax": jax.__version__, "mujoco": mujoco.__version__,
                   "rows": rows}, f, indent=1)  # fmt: skip
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
