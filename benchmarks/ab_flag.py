"""Beam-25 ``generate`` with a module-level switch at two values (default off, A, and on, B), timed
interleaved in one process.

    python benchmarks/ab_flag.py guided_jax.decode.cache CPU_KERNEL --width 64
    python benchmarks/ab_flag.py guided_jax.decode.cpu_kernel THREADS --values 1 0
    taskset -c 1 python benchmarks/ab_flag.py guided_jax.decode.cache ANCESTRY_CACHE --calls 60

This VM's speed drifts by up to 40 % between processes run minutes apart (benchmarks/RESULTS.md),
so a change worth a few per cent is invisible when its A and B run in separate processes. Here
both programs are compiled first (the switch is read when a program is traced), then called
alternately, A B, B A, ..., so drift falls on both alike. Prints the largest difference between
their trajectories (0 for a pure speed change) and each one's median, minimum and 10th
percentile. Problem: ``decode_problem`` (compact config, ``--width``, 3 spheres, one start and goal).
"""

from __future__ import annotations

import argparse
import ast
import importlib
import time

import jax
import numpy as np
from decode_problem import decode_problem  # benchmarks/ is on sys.path when run as a script

from guided_jax.decode import generate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("module", help="the module holding the switch, e.g. guided_jax.decode.cache")
    parser.add_argument("flag", help="a module-level switch read at trace time, e.g. CPU_KERNEL")
    parser.add_argument("--values", nargs=2, default=["False", "True"], metavar=("A", "B"),
                        help="the switch's two values, as Python literals (default False True)")  # fmt: skip
    parser.add_argument("--width", type=int, default=32, help="embed_dim of the compact config")
    parser.add_argument("--beams", type=int, default=25)
    parser.add_argument("--calls", type=int, default=60, help="calls of each program")
    args = parser.parse_args()
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    module = importlib.import_module(args.module)
    if not hasattr(module, args.flag):
        raise SystemExit(f"{args.module} has no attribute {args.flag!r}")
    model, start, goal, cons = decode_problem(width=args.width)
    key = jax.random.key(2)

    def one(key, goal):
        return generate(model, start, goal, cons, key=key, beam_size=args.beams).trajectory

    values = [ast.literal_eval(v) for v in args.values]
    programs = {}
    for value in values:
        setattr(module, args.flag, value)
        jax.clear_caches()  # trace again: the inner jitted functions read the switch when traced
        programs[value] = jax.jit(one).lower(key, goal).compile()
    a, b = (np.asarray(programs[v](key, goal)) for v in values)
    print(f"largest |A - B| over the trajectory: {np.abs(a - b).max():.3g}")
    times = {value: [] for value in values}
    for i in range(args.calls):
        for value in values if i % 2 else values[::-1]:
            started = time.perf_counter()
            jax.block_until_ready(programs[value](key, goal))
            times[value].append(1e3 * (time.perf_counter() - started))
    for value in values:
        t = np.array(times[value])
        print(f"{args.flag}={value}: median {np.median(t):.2f} ms, min {t.min():.2f}, p10 {np.quantile(t, 0.1):.2f} "
              f"({jax.devices()[0]}, width {args.width}, beam {args.beams})")  # fmt: skip


if __name__ == "__main__":
    main()
