"""Where a compiled step spends its time, op by op: a profiler trace summed per HLO op.

    python benchmarks/profile_ops.py train --config paper --batch 256 --out benchmarks/out/prof_train
    python benchmarks/profile_ops.py train --model reference --out benchmarks/out/prof_ref
    python benchmarks/profile_ops.py decode --batch 1024 --out benchmarks/out/prof_decode

``train``: the optimisation step of ``benchmarks/train.py`` (ours or the eqx reference);
``stream``: one ``StreamStepper`` tick (``--beams`` candidates, 3 spheres, ``--width``,
``--donate``: the state donated);
``decode``: beam-25 ``generate`` with 3 spheres vmapped over ``--batch`` goals (0: one problem, no
vmap; compact config, ``--width``; the model, start and constraints as the program's arguments, as
``generate`` passes them, or with ``--constants`` compiled in). The step runs ``--steps`` times
under ``jax.profiler.trace``; every trace event that names an HLO op (GPU kernels on a GPU, thunks
on a CPU) is summed per op. Writes ``ops.json`` (per op: total µs per step, calls per step, its
fusion's HLO text head) and ``optimized_hlo.txt`` (the compiled module) under ``--out``, and
prints the top ``--top`` ops with the share of the step each takes. Times are device (kernel)
times: on a GPU their sum can be below the wall time per step (launch gaps), which is printed too.
"""

from __future__ import annotations

import argparse
import collections
import functools
import glob
import json
import os
import re
import sys
import time

import equinox as eqx
import jax
import optax

sys.path.insert(0, os.path.dirname(__file__))
from decode_problem import batch_of_goals, decode_problem  # noqa: E402  (benchmarks/ is not a package)
from train import add_attention_options, apply_attention_options, make_step  # noqa: E402

from guided_jax.model import CVAE, named_config  # noqa: E402


def train_call(args):
    """(compiled callable, its lowered form) of one training step on a fixed batch."""
    config = named_config(args.config, 3)
    ours = CVAE(config, key=jax.random.key(0))
    if args.model == "reference":
        from reference_model import from_cvae

        ours = from_cvae(ours)
    optimizer = optax.radam(5e-4)
    opt_state = optimizer.init(eqx.filter(ours, eqx.is_array))
    x = jax.random.normal(jax.random.key(1), (args.batch, 64, 3))
    step = make_step(optimizer, 62 * 3, config.num_latents * config.latent_dim)
    key = jax.random.key(2)
    state = [ours, opt_state]

    def call():
        model, opt, loss = step(state[0], state[1], x, key)
        state[0], state[1] = model, opt
        return loss

    return call, step.lower(ours, opt_state, x, key)


def decode_call(args):
    from guided_jax.decode import generate

    model, start, goal, cons = decode_problem(width=args.width)
    keys, goals = batch_of_goals(goal, max(args.batch, 1))
    # as generate() runs: model, start and constraints are the program's arguments (--constants: compiled in)
    one = lambda m, s, c, k, g: generate(m, s, g, c, key=k, beam_size=args.beams).trajectory  # noqa: E731
    run = (
        jax.vmap(one, in_axes=(None, None, None, 0, 0))
        if args.batch
        else (lambda m, s, c, k, g: one(m, s, c, k[0], g[0]))
    )
    inputs = (model, start, cons, keys, goals)
    if args.constants:
        run, inputs = functools.partial(run, model, start, cons), (keys, goals)
    run = jax.jit(run)
    return (lambda: run(*inputs)), run.lower(*inputs)


def stream_call(args):
    from guided_jax.decode import StreamStepper, stream_init

    model, start, goal, cons = decode_problem(width=args.width)
    stepper = StreamStepper(model, donate_state=args.donate)
    fresh = lambda: stream_init(model, start, goal, key=jax.random.key(1), beam_size=args.beams)  # noqa: E731
    holder = {"state": fresh(), "ticks": 0}

    def call():
        if holder["ticks"] >= 60:  # restart before the end: every timed tick generates a sample
            holder["state"], holder["ticks"] = jax.block_until_ready(fresh()), 0
        holder["state"], setpoint = stepper(holder["state"], cons)
        holder["ticks"] += 1
        return setpoint

    call()  # checks the constraints once (stepper._checked holds them prepared)
    return call, stepper._step.lower(holder["state"], stepper._checked[2], *_no_observation(), stepper._kinematics)


def _no_observation():
    from guided_jax.decode.stream import _observation

    return _observation(None, 3)


def fusion_heads(hlo: str) -> dict[str, str]:
    """Op name -> "result shape | source op_name" of its instruction in the optimized HLO."""
    heads = {}
    for match in re.finditer(r"^\s*(?:ROOT )?%?([\w.\-]+) = (\S+) [^\n]*", hlo, re.M):
        source = re.search(r'op_name="([^"]*)"', match.group(0))
        heads.setdefault(match.group(1), f"{match.group(2)[:60]} | {source.group(1)[-140:] if source else ''}")
    return heads


def _sum_ops(planes, skip_op_spans: bool):
    """Per HLO op: summed event ns and event count; and per trace line, (events, ns, a sample)."""
    total_ns, calls, lines = collections.Counter(), collections.Counter(), {}
    for plane in planes:
        for line in plane.lines:
            events = list(line.events)
            sample = [(e.name, dict(e.stats)) for e in events[:2]]
            lines[f"{plane.name} | {line.name}"] = (len(events), sum(e.duration_ns for e in events), repr(sample)[:400])
            if skip_op_spans and "XLA Ops" in line.name:
                continue  # GPU: count kernels (stream lines), not the op spans that contain them
            for event in events:
                op = dict(event.stats).get("hlo_op")
                if op:
                    total_ns[op] += event.duration_ns
                    calls[op] += 1
    return total_ns, calls, lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=["train", "decode", "stream"])
    parser.add_argument("--model", choices=["ours", "reference"], default="ours")
    parser.add_argument("--config", default="paper")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--width", type=int, default=32)
    parser.add_argument("--beams", type=int, default=25)
    parser.add_argument("--donate", action="store_true", help="stream: StreamStepper(donate_state=True)")
    parser.add_argument("--constants", action="store_true",
                        help="decode: the model, start and constraints compiled in as constants, not the program's "
                             "arguments as generate() passes them (before session 20 the only form)")  # fmt: skip
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--top", type=int, default=40)
    add_attention_options(parser)
    parser.add_argument("--out", default="benchmarks/out/profile")
    args = parser.parse_args()
    apply_attention_options(parser, args)
    os.makedirs(args.out, exist_ok=True)

    call, lowered = {"train": train_call, "decode": decode_call, "stream": stream_call}[args.what](args)
    compiled = lowered.compile()
    hlo = getattr(compiled, "compiled", compiled).as_text()  # an eqx Compiled wraps jax's
    with open(os.path.join(args.out, "optimized_hlo.txt"), "w") as f:
        f.write(hlo)
    jax.block_until_ready(call())
    jax.block_until_ready(call())
    started = time.perf_counter()
    for _ in range(args.steps):
        jax.block_until_ready(call())
    wall_ms = 1e3 * (time.perf_counter() - started) / args.steps

    trace_dir = os.path.join(args.out, "trace")
    with jax.profiler.trace(trace_dir):
        for _ in range(args.steps):
            jax.block_until_ready(call())
    (path,) = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))[-1:]
    data = jax.profiler.ProfileData.from_file(path)
    device_planes = [p for p in data.planes if p.name.startswith("/device:")]
    planes = device_planes or [p for p in data.planes if p.name == "/host:CPU"]
    total_ns, calls, lines = _sum_ops(planes, skip_op_spans=bool(device_planes))
    if not total_ns and device_planes:  # no kernel carried its op: fall back to the op spans
        total_ns, calls, lines = _sum_ops(planes, skip_op_spans=False)
    heads = fusion_heads(hlo)
    summed_ms = sum(total_ns.values()) / 1e6 / args.steps
    rows = [dict(op=op, us_per_step=ns / 1e3 / args.steps, calls_per_step=calls[op] / args.steps,
                 share=ns / 1e6 / args.steps / max(summed_ms, 1e-9), hlo=heads.get(op, ""))
            for op, ns in total_ns.most_common()]  # fmt: skip
    summary = dict(what=args.what, args=vars(args), device=str(jax.devices()[0]), jax=jax.__version__,
                   wall_ms_per_step=wall_ms, summed_op_ms_per_step=summed_ms, ops=len(rows),
                   op_calls_per_step=sum(calls.values()) / args.steps, trace_lines=lines, rows=rows)  # fmt: skip
    with open(os.path.join(args.out, "ops.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(f"{args.what} ({args.model if args.what == 'train' else 'beam ' + str(args.beams)}) on {jax.devices()[0]}: "
          f"wall {wall_ms:.2f} ms/step, op time summed {summed_ms:.2f} ms/step over {len(rows)} ops, "
          f"{summary['op_calls_per_step']:.0f} op calls/step")  # fmt: skip
    for r in rows[: args.top]:
        print(f"{r['us_per_step']:10.1f} us {100 * r['share']:5.1f}% x{r['calls_per_step']:6.0f}  {r['op'][:40]:40s} "
              f"{r['hlo'][:160]}")  # fmt: skip


if __name__ == "__main__":
    main()
