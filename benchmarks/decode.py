"""Decoding latency and throughput (untrained weights; speed does not depend on them).

    python benchmarks/decode.py                  # CPU: every row, compact config (the shipped models)
    python benchmarks/decode.py --config paper   # the paper's 10 layers of 8 heads x 2
    python benchmarks/decode.py --batch 1024     # also vmapped generate over many goals

Rows: ``stream_step`` per setpoint through a ``StreamStepper`` (beam 1; beam 25 with 3 sphere
obstacles, also with ``donate_state=True``), and beam 25 through plain ``stream_step(model, ...)``; ``generate``
per whole trajectory (T = 64; beam 1, 5, 25; obstacles with beams > 1); ``naive`` is a
decoder that recomputes the whole prefix at every step (``train.evaluate.greedy_decode``),
against the KV-cached mean path (``decode.mean_path``); ``batched`` is vmapped ``generate``
over ``--batch`` goals. Median of ``--repeat`` timed calls after a compiling warm-up. JSON to
``--json``. On CPU, beams > 1 decode through the compiled step (``decode/cpu_kernel``) where it
builds; ``--xla-decoder`` times the same rows with the decoder step as XLA ops.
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
from decode_problem import batch_of_goals, decode_problem  # benchmarks/ is on sys.path when run as a script

from guided_jax.decode import Constraints, StreamStepper, cache, generate, mean_path, stream_init, stream_step
from guided_jax.model import attention
from guided_jax.model.config import CONFIGS
from guided_jax.train.evaluate import greedy_decode

STREAM_TICKS = 500  # setpoints timed per stream_step row (about eight episodes)


def _median_ms(fn, repeat: int) -> float:
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="compact", choices=sorted(CONFIGS),
                        help="model config (default compact: what the pretrained models use)")  # fmt: skip
    parser.add_argument("--width", type=int, default=None,
                        help="embed_dim over the config's (the shipped panda-ee: compact at width 64)")  # fmt: skip
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--batch", type=int, default=0, help="goals for the vmapped row (0: skip)")
    parser.add_argument("--json", default="benchmarks/out/decode.json")
    parser.add_argument("--sync-dispatch", action="store_true",
                        help="jax_cpu_enable_async_dispatch=False: calls run in the calling thread")  # fmt: skip
    parser.add_argument("--xla-decoder", action="store_true",
                        help="beam steps as XLA ops, not the compiled CPU step (cache.CPU_KERNEL = False)")  # fmt: skip
    args = parser.parse_args()
    if args.sync_dispatch:
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    if args.xla_decoder:
        cache.CPU_KERNEL = False

    model, start, goal, obstacles = decode_problem(args.config, args.width)
    H = 64
    plain = Constraints.create(3, obstacle_centers=None)
    rows = []

    def record(name, ms, **extra):
        rows.append(dict(name=name, ms=ms, **extra))
        print(f"{name:40s} {ms:10.3f} ms", flush=True)

    stepper, donating = StreamStepper(model), StreamStepper(model, donate_state=True)
    for name, step, beams, cons in (
        ("stream_step beam 1", stepper, 1, plain),
        ("stream_step beam 25 + obstacles", stepper, 25, obstacles),
        ("stream_step beam 25 + obstacles, state donated", donating, 25, obstacles),
        ("stream_step beam 25 + obstacles, model as argument", lambda st, c: stream_step(model, st, c), 25, obstacles),
    ):
        # a control loop: whole episodes of H - 2 setpoints, a fresh stream_init (not timed) after
        # each; the median over STREAM_TICKS setpoints
        fresh = lambda b=beams: stream_init(model, start, goal, key=jax.random.key(1), beam_size=b, horizon=H)  # noqa: E731
        holder = {"state": step(fresh(), cons)[0], "ticks": 1}

        def tick(cons=cons, holder=holder, step=step):
            holder["state"], setpoint = step(holder["state"], cons)
            holder["ticks"] += 1
            return setpoint

        times = []
        for _ in range(max(args.repeat, STREAM_TICKS)):
            if holder["ticks"] >= H - 2:
                holder["state"], holder["ticks"] = jax.block_until_ready(fresh()), 0
            started = time.perf_counter()
            jax.block_until_ready(tick())
            times.append(time.perf_counter() - started)
        record(name, 1e3 * float(np.median(times)))
    for beams in (1, 5, 25):
        cons = plain if beams == 1 else obstacles
        ms = _median_ms(lambda b=beams, c=cons: generate(model, start, goal, c, key=jax.random.key(2), beam_size=b,
                                                          horizon=H).trajectory, args.repeat)  # fmt: skip
        record(f"generate T=64 beam {beams}{' + obstacles' if beams > 1 else ''}", ms)
    z = jnp.zeros((model.config.num_latents, model.config.latent_dim))
    s, g = model.normalizer.encode(start), model.normalizer.encode(goal)
    cached = jax.jit(lambda: mean_path(model.cvae.decoder, z, s, g, H))
    t_cached = _median_ms(cached, args.repeat)
    # the naive decoder at its fastest for one trajectory: plain masked attention (one block),
    # and the blocked causal attention that training uses; the faster of the two counts
    t_naive_by_block = {}
    for block in (H, attention.CPU_CAUSAL_BLOCK):
        default, attention.CAUSAL_BLOCK = attention.CAUSAL_BLOCK, block  # read when traced
        naive = jax.jit(lambda: greedy_decode(model.cvae, s, g, z, H))
        t_naive_by_block[block] = _median_ms(naive, max(args.repeat // 4, 3))
        attention.CAUSAL_BLOCK = default
    by_block = ", ".join(f"{b}: {t:.3f}" for b, t in t_naive_by_block.items())
    print(f"naive full recompute, ms by causal block: {by_block}")
    t_naive = min(t_naive_by_block.values())
    record("mean path T=64, KV cache", t_cached)
    record("mean path T=64, naive full recompute", t_naive, speedup=t_naive / t_cached)
    print(f"KV cache speed-up over recomputation: {t_naive / t_cached:.1f}x")
    if args.batch:
        keys, goals = batch_of_goals(goal, args.batch)
        run = jax.jit(jax.vmap(lambda k, gl: generate(model, start, gl, obstacles, key=k, beam_size=25,
                                                      horizon=H).trajectory))  # fmt: skip
        ms = _median_ms(lambda: run(keys, goals), 3)
        record(f"batched generate beam 25, {args.batch} goals", ms, trajectories_per_s=args.batch / ms * 1e3)
        print(f"  {args.batch / ms * 1e3:.0f} trajectories/s")
    machine = f"{platform.node()} {platform.machine()}, {os.cpu_count()} cores, {jax.devices()[0]}"
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as f:
        json.dump({"machine": machine, "jax": jax.__version__, "config": args.config, "width": model.config.embed_dim,
                   "cpu_kernel": cache._cpu_kernel(), "rows": rows}, f, indent=1)  # fmt: skip
    print(f"machine: {machine}; wrote {args.json}")


if __name__ == "__main__":
    main()
