"""What one compiled op costs on this backend, whatever its work: a 62-step ``lax.scan`` whose
body runs ``--ops`` tiny ops on a (25, 32) array, kept apart by ``optimization_barrier`` so that
XLA cannot fuse them. Compare with the op count of a decoding step (``profile_ops.py``).

    taskset -c 1 python benchmarks/op_cost.py --ops 10 --kind elementwise
    taskset -c 1 python benchmarks/op_cost.py --ops 100 --kind dot
(with ``XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"``)

``elementwise``: ``tanh(x) * 1.01`` (one fusion of 800 elements); ``dot``: ``tanh(x @ W)``, W (32, 32).
``matmul``: not an op's overhead but the core's float32 throughput, (256, 256) @ (256, 256) in GFLOP/s:
on this VM the decoder's dense products halved in speed in some hours while the op cost held
(benchmarks/RESULTS.md, session 28), so ``--kind matmul`` tells such an hour from a fast one.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

STEPS = 62  # a T = 64 generate's scan length


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ops", type=int, default=10, help="ops per scan step")
    parser.add_argument("--kind", choices=("elementwise", "dot", "matmul"), default="elementwise")
    parser.add_argument("--repeat", type=int, default=30)
    args = parser.parse_args()
    if args.kind == "matmul":
        return matmul_throughput(args.repeat)
    weight = jnp.eye(32) * 0.5

    def body(x, _):
        for _ in range(args.ops):
            x = jnp.tanh(x) * 1.01 if args.kind == "elementwise" else jnp.tanh(x @ weight)
            x = jax.lax.optimization_barrier(x)
        return x, None

    median = median_scan_seconds(body, jnp.ones((25, 32)), args.repeat)
    print(f"{args.kind}, {args.ops} ops per step: {median * 1e3:.3f} ms per scan, "
          f"{median / STEPS / args.ops * 1e6:.2f} us per op and step ({jax.devices()[0]})")  # fmt: skip


def median_scan_seconds(body, x, repeat: int) -> float:
    """Median seconds of a compiled ``STEPS``-step ``lax.scan`` of ``body`` from ``x``, after a warm-up call."""
    run = jax.jit(lambda x: jax.lax.scan(body, x, None, length=STEPS)[0])
    run(x).block_until_ready()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        run(x).block_until_ready()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def matmul_throughput(repeat: int, n: int = 256) -> None:
    """Prints the float32 GFLOP/s of an (n, n) @ (n, n) product in a 62-step scan."""
    a = jax.random.normal(jax.random.key(0), (n, n)) / n
    median = median_scan_seconds(lambda x, _: (x @ a, None), jnp.eye(n), repeat)
    print(f"matmul ({n}, {n}) @ ({n}, {n}): {median / STEPS * 1e6:.1f} us each, "
          f"{2 * n**3 * STEPS / median / 1e9:.1f} GFLOP/s ({jax.devices()[0]})")  # fmt: skip


if __name__ == "__main__":
    main()
