"""Beam-25 ``generate`` with a module-level switch at two values (default off, A, and on, B), timed
interleaved in one process.

    python benchmarks/ab_flag.py guided_jax.decode.cache CPU_KERNEL --width 64
    python benchmarks/ab_flag.py guided_jax.decode.cpu_kernel THREADS --values 1 0
    taskset -c 1 python benchmarks/ab_flag.py guided_jax.decode.cache ANCESTRY_CACHE --calls 60
    python benchmarks/ab_flag.py guided_jax.decode.truncated CPU_NDTRI --stream --donate --calls 20
    python benchmarks/ab_flag.py guided_jax.decode.stream CPU_GUIDED_SELECT --stream --donate --default-dispatch
    git worktree add /tmp/base HEAD && python benchmarks/ab_flag.py guided_jax.decode.cpu_kernel TARGET \
        --baseline-kernel /tmp/base --values "'guided_jax_beam_step_baseline'" "'guided_jax_beam_step'"

The CPU time printed beside (``time.process_time``, all the process's threads, spin included) did
not shed the hypervisor's steal here: with 44 % of the busy time stolen it was 71 ms against a
median of 81 ms wall (session 26), so it is no cure for a slow phase.
This VM's speed drifts by up to 40 % between processes run minutes apart (benchmarks/RESULTS.md),
so a change worth a few per cent is invisible when its A and B run in separate processes. Here
both programs are compiled first (the switch is read when a program is traced), then called
alternately, A B, B A, ..., so drift falls on both alike. Prints the largest difference between
their trajectories (0 for a pure speed change) and each one's median, minimum and 10th
percentile. Problem: ``decode_problem`` (compact config, ``--width``, 3 spheres, one start and goal);
the model, start and constraints are the compiled program's arguments, as ``generate`` passes
them (``--constants``: compiled in, which lets XLA fold what depends on them alone: 1.9 ms of a
~10 ms beam-25 generate in session 20, so A/B figures of the two forms do not compare).
``--as-generate``: the program ``generate()`` itself runs, its arguments prepared by generate's own
checks on every call (so the constraint kinds are known and the weights packed once, as for a
user; the outer jit of the default form sees traced constraints and packs the weights in the
program; session 24's A/Bs).
``--baseline-kernel DIR`` builds the CPU kernels from another checkout's sources (a git worktree
of the baseline) and registers them as ``cpu_kernel.TARGET + "_baseline"`` (and the penalty's
likewise): two builds of the C++ kernel, A/B in one process.
"""

from __future__ import annotations

import argparse
import ast
import functools
import importlib
import time
from typing import NamedTuple

import jax
import numpy as np
from decode_problem import decode_problem  # benchmarks/ is on sys.path when run as a script

from guided_jax.decode import StreamStepper, generate, stream_init


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("module", help="the module holding the switch, e.g. guided_jax.decode.cache")
    parser.add_argument("flag", help="a module-level switch read at trace time, e.g. CPU_KERNEL")
    parser.add_argument("--values", nargs=2, default=["False", "True"], metavar=("A", "B"),
                        help="the switch's two values, as Python literals (default False True)")  # fmt: skip
    parser.add_argument("--width", type=int, default=32, help="embed_dim of the compact config")
    parser.add_argument("--beams", type=int, default=25)
    parser.add_argument("--calls", type=int, default=60, help="calls of each program")
    parser.add_argument("--baseline-kernel", metavar="DIR",
                        help="register the CPU kernels built from DIR's sources as TARGET + '_baseline'")  # fmt: skip
    parser.add_argument("--donate", action="store_true", help="with --stream: StreamStepper(donate_state=True)")
    parser.add_argument("--constants", action="store_true",
                        help="model, start and constraints as compiled-in constants (before session 20 the only "
                             "form; generate() passes them as arguments, and XLA then folds less)")  # fmt: skip
    parser.add_argument("--as-generate", action="store_true",
                        help="time the program generate() runs, with its own argument checks per call")  # fmt: skip
    parser.add_argument("--stream", action="store_true",
                        help="time StreamStepper ticks (--calls episodes of each), not generate")  # fmt: skip
    parser.add_argument("--default-dispatch", action="store_true",
                        help="keep JAX's default (asynchronous) CPU dispatch; otherwise synchronous")  # fmt: skip
    args = parser.parse_args()
    if not args.default_dispatch:
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    if args.baseline_kernel:
        register_baseline_kernel(args.baseline_kernel)
    module = importlib.import_module(args.module)
    if not hasattr(module, args.flag):
        raise SystemExit(f"{args.module} has no attribute {args.flag!r}")
    model, start, goal, cons = decode_problem(width=args.width)
    key = jax.random.key(2)

    values = [ast.literal_eval(v) for v in args.values]
    if args.stream:
        return stream_ab(module, args, values, model, start, goal, cons)
    if args.as_generate:
        return generate_ab(module, args, values, model, start, goal, cons, key)

    def one(model, start, cons, key, goal):  # as generate() runs: all of them arguments of the program
        return generate(model, start, goal, cons, key=key, beam_size=args.beams).trajectory

    inputs = (model, start, cons, key, goal)
    if args.constants:  # model, start and constraints compiled in (XLA folds what depends on them alone)
        one, inputs = functools.partial(one, model, start, cons), (key, goal)
    programs = {}
    for value in values:
        setattr(module, args.flag, value)
        jax.clear_caches()  # trace again: the inner jitted functions read the switch when traced
        programs[value] = jax.jit(one).lower(*inputs).compile()
    _report(args, values, lambda value: _Trajectory(programs[value](*inputs)))


def generate_ab(module, args, values, model, start, goal, cons, key) -> None:
    """``--as-generate``: generate's own program (``generate._generate_program``) compiled with the
    switch at each value, each call preparing its arguments as ``generate`` does."""
    gen = importlib.import_module("guided_jax.decode.generate")

    def prepared():
        return gen._arguments(model, start, goal, cons, key, None, args.beams, "beam", 1.0, 64, True)

    programs = {}
    for value in values:
        setattr(module, args.flag, value)
        jax.clear_caches()  # trace again: the inner jitted functions read the switch when traced
        positional, static = prepared()
        weights = gen._packed_weights(model)  # packed under this value (it may change the packing)
        program = jax.jit(gen._generate_program, static_argnames=gen.STATIC)
        programs[value] = (program.lower(model, *positional, weights, **static).compile(), weights)

    def run(value):
        program, weights = programs[value]
        return program(model, *prepared()[0], weights)

    _report(args, values, run)


def _report(args, values, run) -> None:
    """The largest trajectory difference of ``run(value)`` between the values, then each one's
    median, minimum and p10 over ``--calls`` alternating calls."""
    a, b = (np.asarray(run(v).trajectory) for v in values)
    print(f"largest |A - B| over the trajectory: {np.abs(a - b).max():.3g}")
    times, cpu = {value: [] for value in values}, {value: [] for value in values}
    for i in range(args.calls):
        for value in values if i % 2 else values[::-1]:
            started, started_cpu = time.perf_counter(), time.process_time()
            jax.block_until_ready(run(value))
            times[value].append(1e3 * (time.perf_counter() - started))
            cpu[value].append(1e3 * (time.process_time() - started_cpu))
    for value in values:
        t = np.array(times[value])
        print(f"{args.flag}={value}: median {np.median(t):.2f} ms, min {t.min():.2f}, p10 {np.quantile(t, 0.1):.2f}; "
              f"CPU time of the process's threads {np.median(cpu[value]):.2f} ms median "
              f"({jax.devices()[0]}, width {args.width}, beam {args.beams})")  # fmt: skip


def register_baseline_kernel(checkout: str) -> None:
    """Build ``checkout``'s copy of the CPU kernels and register them under ``_baseline`` names."""
    import ctypes
    from pathlib import Path

    from guided_jax.decode import cpu_kernel

    if not cpu_kernel.available():
        raise SystemExit("the CPU kernel is unavailable here")
    here = Path(cpu_kernel.__file__).parent
    there = Path(checkout) / here.relative_to(Path(cpu_kernel.__file__).parents[3])
    sources, headers = cpu_kernel.SOURCES, cpu_kernel.HEADERS
    present = lambda files: tuple(there / p.name for p in files if (there / p.name).exists())  # noqa: E731  (older: fewer)
    theirs = present(sources)
    try:
        cpu_kernel.SOURCES, cpu_kernel.HEADERS = theirs, present(headers)
        library = ctypes.cdll.LoadLibrary(str(cpu_kernel.build(cpu_kernel._compiler())))
    finally:
        cpu_kernel.SOURCES, cpu_kernel.HEADERS = sources, headers
    symbols = {cpu_kernel.TARGET: "GuidedJaxBeamStep", cpu_kernel.PENALTY_TARGET: "GuidedJaxSweptPenalty"}
    for target, symbol in symbols.items():
        jax.ffi.register_ffi_target(target + "_baseline", jax.ffi.pycapsule(getattr(library, symbol)), platform="cpu")
    print(f"baseline kernels: {', '.join(p.name for p in theirs)} from {there}")


class _Trajectory(NamedTuple):
    """A bare trajectory as ``_report`` reads a result (a pytree: waited on like one)."""

    trajectory: jax.Array


class _Compiled:
    """A jitted function compiled on its first call and fixed from then on (``jax.clear_caches``
    would otherwise let it trace again, with the switch's other value)."""

    def __init__(self, jitted):
        self.jitted, self.compiled = jitted, None

    def __call__(self, *args):
        if self.compiled is None:
            self.compiled = self.jitted.lower(*args).compile()
        return self.compiled(*args)


def _copy(state):
    return jax.block_until_ready(jax.tree.map(lambda a: a.copy() if isinstance(a, jax.Array) else a, state))


def stream_ab(module, args, values, model, start, goal, cons, horizon: int = 64) -> None:
    """StreamStepper ticks at ``--beams`` with the switch at each value: whole episodes of
    horizon - 2 setpoints, each from the same (untimed) ``stream_init`` state, ticks of A and B interleaved."""
    fresh = lambda: stream_init(model, start, goal, key=jax.random.key(1), beam_size=args.beams, horizon=horizon)  # noqa: E731
    steppers, first = {}, {}
    for value in values:
        setattr(module, args.flag, value)
        jax.clear_caches()
        steppers[value] = StreamStepper(model, donate_state=args.donate)
        steppers[value]._step = _Compiled(steppers[value]._step)
        first[value] = fresh()  # made with this value too (the switch may change the state's layout)
        jax.block_until_ready(steppers[value](_copy(first[value]), cons))  # compiled with this value
    setpoints = {v: [] for v in values}
    times = {v: [] for v in values}
    for episode in range(args.calls):
        states = {v: _copy(s) for v, s in first.items()}  # each episode from the same first state
        for _ in range(horizon - 2):
            for value in values if episode % 2 else values[::-1]:
                started = time.perf_counter()
                states[value], setpoint = jax.block_until_ready(steppers[value](states[value], cons))
                times[value].append(1e6 * (time.perf_counter() - started))
                if episode == 0:
                    setpoints[value].append(np.asarray(setpoint))
    a, b = (np.stack(setpoints[v]) for v in values)
    print(f"largest |A - B| over the first episode's setpoints: {np.abs(a - b).max():.3g}")
    for value in values:
        t = np.array(times[value])
        print(f"{args.flag}={value}: median {np.median(t):.1f} us, min {t.min():.1f}, p10 {np.quantile(t, 0.1):.1f} "
              f"per setpoint ({jax.devices()[0]}, width {args.width}, {args.beams} candidates)")  # fmt: skip


if __name__ == "__main__":
    main()
