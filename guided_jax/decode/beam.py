"""Beam search (paper §II-E) as one batched ``lax.top_k`` per step.

S beams each propose S candidates from their guided (tempered, bounded, via-point) predictive;
each candidate's total score is its beam's score plus the candidate's log-density under the
model's predictive, minus the obstacle penalty ``gamma * sum max(delta² - d², 0)``, d the
distance from the sphere's centre o to the end effector's step (the segment from the beam's last
position to the candidate: paper §II-E's |ee - o| for a step that ends nearest to o, and a step
that would jump through a sphere between two samples outside it is penalised too), plus the
same for the step after the candidate and the search aids described at ``OBSTACLE_LOOKAHEAD``.
The top S of the S × S extensions continue: one ``top_k`` over the flattened axis and one
gather of every state array by the parents' indices (for the KV caches, fused into the new
token's write: ``decode_beams(..., parent)``). With S = 1 and no obstacles it draws exactly
what plain sampling draws with the same key (tested).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool

from guided_jax.decode import threefry
from guided_jax.decode.cache import decode_beams, init_beams
from guided_jax.decode.constraints import SEARCH_MARGIN, Constraints, known_kind
from guided_jax.decode.generate import (
    GenerateResult,
    Guided,
    _end_effector,
    _guided,
    _guided_draw,
    _guided_quantile,
    _guided_truncation,
    _normalised,
    _satisfaction,
    _when,
)
from guided_jax.decode.truncated import Truncation, uniform
from guided_jax.model.attention import input_major
from guided_jax.model.trained import TrajectoryModel
from guided_jax.train.losses import gaussian_nll

NEG = -1e30  # score of candidates that must never win (large negative, not -inf: no NaN)


def candidate_draws(keys, d: int):
    """The uniform draws (B, R, d) of candidates with ``keys`` (B, R) (``truncated.uniform``)."""
    return jax.vmap(jax.vmap(lambda k: uniform(k, (d,))))(keys)


# Obstacle search (paper §II-E's beam search, made robust for sharp models; measured in
# benchmarks/RESULTS.md): the penalty also sees the step after a candidate, extrapolated at
# constant velocity for up to OBSTACLE_LOOKAHEAD steps (the last sample's: its step into the goal),
# and beams whose predicted step comes within (1 + NEAR_MARGIN) radii of a sphere draw every
# other candidate from an EXPLORE_NEAR_OBSTACLES times wider predictive. Scores stay
# log p - penalty under the model's own predictive.
OBSTACLE_LOOKAHEAD = 10
EXPLORE_NEAR_OBSTACLES = 10.0  # 3 until session 27's sharper panda-ee: a predictive std of ~0.4 cm
NEAR_MARGIN = 0.65  # 1.5 radii grown by the 10 % SEARCH_MARGIN, as measured


def step_draws(key, beams: int, candidates: int, d: int):
    """The draws (beams, candidates, d) of one beam-search step from its key, as one array of
    one threefry call (a key per candidate cost twice the bits: 5 of the 30 ms of a beam-25
    generate); with one beam and one candidate, exactly plain sampling's ``uniform(key, (d,))``."""
    return uniform(key, (beams, candidates, d))


def score_candidates(keys, mean, std, x_t, x_prev, score, j, ncons, cons, norm, temperature, kinematics, *, goal,
                     horizon):  # fmt: skip
    """R guided candidates for each of B beams and their total scores.

    ``keys`` (B, R); per beam ``mean``/``std``/``x_t``/``x_prev`` (B, d) and ``score`` (B,).
    Returns candidates (B, R, d), feasibility (B, R), their log-density under the model's
    predictive (B, R), and beam score + log-density - obstacle penalty (B, R). ``goal`` (d,,
    normalised) is sample ``horizon - 1``, kept reachable under velocity and acceleration bounds.
    """
    u = candidate_draws(keys, mean.shape[-1])
    return score_draws(u, mean, std, x_t, x_prev, score, j, ncons, cons, norm, temperature, kinematics, goal=goal,
                       horizon=horizon)  # fmt: skip


class BeamPredictive(NamedTuple):
    """What the candidates of B beams are drawn from at one step: each beam's guided
    predictive (B, d) fields, which candidates take the widened one (B, R), and the
    truncation intervals of both widths (B, 2, d). Computed once per beam and step; beam
    search carries it from the step that decodes the beams to the step that draws from them,
    since XLA CPU fused these intervals into the per-candidate draw, recomputing their
    ``log_ndtr`` for each of the R candidates (``optimization_barrier`` did not stop it)."""

    guided: Guided
    wide: Bool[Array, "B R"]
    intervals: Truncation | None  # None: computed per candidate (a caller that cannot carry them)


def _end_effector_of(x, norm, kinematics):  # x (d,) normalised -> (3,) end-effector position (m)
    return _end_effector(norm.decode(x)[None], kinematics)[0]


def _step_after(x, x_t, j, goal, horizon):  # (..., d): where the step after sample x leads (normalised)
    ahead = jnp.clip(horizon - 2 - j, 0, OBSTACLE_LOOKAHEAD)
    return jnp.where(j >= horizon - 2, goal, x + ahead * (x - x_t))


def beam_predictive(mean, std, x_t, x_prev, j, ncons, cons, norm, temperature, kinematics, *, goal, horizon,
                    candidates: int, intervals: bool = True) -> BeamPredictive:  # fmt: skip
    """:class:`BeamPredictive` of sample ``j`` for beams with predictive ``mean``/``std`` and
    last samples ``x_t``/``x_prev`` (B, d), ``candidates`` (R) each; without ``intervals``, the
    draw computes each candidate's interval itself (one fused pass: what a caller that draws
    in the same step had best do, since XLA would fuse the per-beam ones in and recompute them
    at both widths for every candidate)."""

    def guided(mean, std, x_t, x_prev):
        return _guided(mean, std, x_t, x_prev, j, ncons, norm.scale, temperature, goal, horizon)

    g = jax.vmap(guided)(mean, std, x_t, x_prev)  # per beam (B, d): shared by its R candidates
    obstacles = cons.obstacles
    end_effector = jax.vmap(lambda x: _end_effector_of(x, norm, kinematics))

    def widened():  # (B, R): odd candidates of beams whose predicted step nears a sphere
        ee_t, ee_mean = end_effector(x_t), end_effector(g.mean)
        ee_after = end_effector(_step_after(g.mean, x_t, j, goal, horizon))
        grow = 1 + NEAR_MARGIN
        near = obstacles.near(ee_mean, ee_t, grow) | obstacles.near(ee_after, ee_mean, grow)  # (B,)
        odd = jnp.arange(candidates) % 2 == 1
        return near[:, None] & odd[None]

    narrow = lambda: jnp.zeros((mean.shape[0], candidates), bool)  # noqa: E731
    wide = _when(known_kind(cons, "obstacles"), obstacles.active.any(), widened, narrow)
    return BeamPredictive(g, wide, _guided_truncation(_both_widths(g)) if intervals else None)


def _both_widths(g: Guided) -> Guided:
    """Per-beam ``g`` (B, d) at both widths: std (B, 2, d), the other fields (B, 1, d)."""
    both = jax.tree.map(lambda a: a[:, None], g)
    return both._replace(std=both.std * jnp.array([1.0, EXPLORE_NEAR_OBSTACLES], g.std.dtype)[:, None])


def _dimension_major(a):  # (B, ., d) -> (d, B, .)
    return jnp.moveaxis(a, -1, 0)


def _end_effector_major(x, norm, kinematics):  # x (d, *N) normalised -> (3, *N) end-effector positions (m)
    point = lambda x: _end_effector_of(x, norm, kinematics)  # noqa: E731
    for axis in range(1, x.ndim):  # one vmap per trailing axis, points staying dimension-major
        point = jax.vmap(point, in_axes=axis, out_axes=axis)
    return point(x)


# Candidates written to memory before the penalty and density read them (``_materialised``):
# beam-25 ``generate`` 7-13 % faster on this CPU (benchmarks/RESULTS.md, session 15; not measured on
# GPUs). False: off; True: on; None (the default): on CPUs. Read when a program is traced.
MATERIALISE_CANDIDATES: bool | None = None


def _materialise() -> bool:
    return jax.default_backend() == "cpu" if MATERIALISE_CANDIDATES is None else MATERIALISE_CANDIDATES


def _materialised(x, j):
    """``x`` (..., n), written to memory before its consumers read it. XLA's CPU backend fuses the
    candidates' cheap final selects into each consumer and, inside the penalty's and density's
    reductions, recomputed them per sphere and coordinate (~25 times per candidate: 97 of a beam
    step's ~450 µs, measured); it drops ``optimization_barrier`` before fusing, but cannot fold a
    ``dynamic_update_slice`` at an offset it does not know (``min(j, 0)``: 0 at every step j >= 1)."""
    buffer = jnp.zeros((*x.shape[:-1], x.shape[-1] + 1), x.dtype)
    offset = (0,) * (x.ndim - 1) + (jnp.minimum(j, 0),)
    return jax.lax.dynamic_update_slice(buffer, x, offset)[..., : x.shape[-1]]


# The candidates' obstacle penalty as one compiled CPU call (``cpu_kernel.swept_penalty``) rather
# than XLA's scalar loop: beam-25 ``generate`` 5-12 % faster on this CPU, the streaming step
# unchanged (benchmarks/RESULTS.md, session 16). False: off; True: on (an error where the kernel
# cannot be built); None (the default): on CPUs where it builds. Read when a program is traced.
CPU_PENALTY: bool | None = None


def _cpu_penalty() -> bool:
    from guided_jax.decode import cpu_kernel

    return cpu_kernel.switched_on(CPU_PENALTY, "CPU_PENALTY")


# The selection's top-k as one compiled CPU call (``cpu_kernel.top_k``, ``lax.top_k`` bit for bit):
# beam-25 ``generate`` ~2 % faster on this CPU (benchmarks/RESULTS.md, session 18). False: off;
# True: on (an error where the kernel cannot be built); None (the default): on CPUs where it
# builds. Read when a program is traced.
CPU_TOP_K: bool | None = None


def top_k(values, k: int):
    """``lax.top_k(values, k)``, by the compiled CPU call where ``CPU_TOP_K`` says so."""
    from guided_jax.decode import cpu_kernel

    if cpu_kernel.switched_on(CPU_TOP_K, "CPU_TOP_K"):
        return cpu_kernel.top_k(values, k)
    return jax.lax.top_k(values, k)


def score_predictive(u, predictive: BeamPredictive, mean, std, x_t, score, j, cons, norm, kinematics, *, goal,
                     horizon):  # fmt: skip
    """:func:`score_draws` from the step's :func:`beam_predictive`.

    Candidates are drawn and scored dimension-major, (d, B, R): XLA's CPU loops vectorise
    along the last axis, and with d (3) last the candidates' quantile and penalty ran 2x slower
    (measured: beam-25 ``generate`` 26.6 -> 22.4 ms for the quantile alone)."""
    cand = _candidates(_dimension_major(u), predictive, cons, j)
    obstacles = cons.obstacles
    end_effector = lambda x: _end_effector_major(x, norm, kinematics)  # noqa: E731

    def swept(cand):  # (B, R): the candidate's swept step and the step after it
        x_last = _dimension_major(x_t)[..., None]  # (d, B, 1)
        ee_t, ee_cand = end_effector(x_last), end_effector(cand)
        after = end_effector(_step_after(cand, x_last, j, goal[:, None, None], horizon))
        if _cpu_penalty():
            from guided_jax.decode.cpu_kernel import swept_penalty

            return swept_penalty(ee_t, ee_cand, after, obstacles, 1 + SEARCH_MARGIN)
        return obstacles.penalty_major(ee_cand, ee_t) + obstacles.penalty_major(after, ee_cand)

    zeros = jnp.zeros(u.shape[:2], u.dtype)
    ok = jnp.broadcast_to(predictive.guided.feasible[:, None], u.shape[:2])
    penalty = _when(known_kind(cons, "obstacles"), obstacles.active.any(), lambda: swept(cand), lambda: zeros)
    cand = jnp.moveaxis(cand, 0, -1)  # (B, R, d)
    cand_logp = -gaussian_nll(cand, mean[:, None], std[:, None]).sum(-1)  # summed over d last: a sum over the
    return cand, ok, cand_logp, score[:, None] + cand_logp - penalty  # leading axis rounded differently under vmap


def _known_unbounded(cons) -> bool:
    """Whether the program knows there are no bounds: every interval open, a draw ndtri(u) alone."""
    return known_kind(cons, "bounds") is False


def _candidates(u, predictive: BeamPredictive, cons, j):
    """The candidates (d, B, R) drawn at dimension-major uniforms ``u`` (d, B, R) from the
    step's :func:`beam_predictive` (the widened std where ``predictive.wide``)."""
    guided, wide = predictive.guided._replace(feasible=None), predictive.wide
    unbounded = _known_unbounded(cons)
    if predictive.intervals is None:
        g = jax.tree.map(lambda a: _dimension_major(a[:, None]), guided)  # (d, B, 1)
        widen = jnp.where(wide, EXPLORE_NEAR_OBSTACLES, 1.0)
        cand = _guided_draw(u, g._replace(std=g.std * widen), unbounded)  # all B x R at once: no vmap
    else:
        pick = lambda a: jnp.where(wide, a[..., 1:2], a[..., 0:1])  # noqa: E731  (d, B, 2) -> (d, B, R)
        both = jax.tree.map(_dimension_major, _both_widths(guided))  # std (d, B, 2), the rest (d, B, 1)
        intervals = jax.tree.map(_dimension_major, predictive.intervals)
        cand = _guided_quantile(u, both._replace(std=pick(both.std)), jax.tree.map(pick, intervals), unbounded)
    return _materialised(cand, j) if _materialise() else cand


# One beam-search step's candidates, scores, top-k and the chosen candidates' gathers as one
# compiled CPU call (``cpu_kernel.beam_select``) rather than ~15 XLA ops around the quantile,
# penalty and top-k calls, for end-effector models (no forward kinematics in the penalty); the
# quantile in the call too where the program knows there are no bounds. False: off; True: on (an
# error where the kernel cannot be built); None (the default): on CPUs where it builds. Read when
# a program is traced.
CPU_SELECT: bool | None = None


def _cpu_select(kinematics) -> bool:
    from guided_jax.decode import cpu_kernel

    return kinematics is None and cpu_kernel.switched_on(CPU_SELECT, "CPU_SELECT")


def select_candidates(draws, predictive: BeamPredictive, mean, std, x_t, score, j, cons, norm, *, goal, horizon,
                      k):  # fmt: skip
    """:func:`score_predictive` and ``top_k`` of the totals as one call (``CPU_SELECT``) from the
    uniforms ``draws`` (S, B, R, d) of every step, sample ``j`` drawn from row ``j - 1`` (clamped; read
    inside the call where it draws the candidates itself): the ``k`` best totals, their flat
    indices (k,), the candidates (k, d) and their log-densities (k,)."""
    from guided_jax.decode import cpu_kernel

    guided = predictive.guided
    quantile = _known_unbounded(cons)  # the call draws by ndtri(u) itself
    if quantile:
        samples = draws
    else:
        u = draws[jnp.clip(j - 1, 0, draws.shape[0] - 1)]
        samples = jnp.moveaxis(_candidates(_dimension_major(u), predictive, cons, j), 0, -1)[None]
    return cpu_kernel.beam_select(
        samples, guided.mean, guided.std, predictive.wide, mean, std, x_t, score, norm, goal, j, cons.obstacles,
        quantile=quantile, horizon=horizon, lookahead=OBSTACLE_LOOKAHEAD, widen=EXPLORE_NEAR_OBSTACLES,
        grow=1 + SEARCH_MARGIN, k=k,
    )  # fmt: skip


def score_draws(u, mean, std, x_t, x_prev, score, j, ncons, cons, norm, temperature, kinematics, *, goal, horizon):
    """:func:`score_candidates` from the candidates' uniform draws ``u`` (B, R, d)."""
    predictive = beam_predictive(mean, std, x_t, x_prev, j, ncons, cons, norm, temperature, kinematics, goal=goal,
                                 horizon=horizon, candidates=u.shape[1], intervals=False)  # fmt: skip
    return score_predictive(u, predictive, mean, std, x_t, score, j, cons, norm, kinematics, goal=goal,
                            horizon=horizon)  # fmt: skip


@functools.partial(jax.jit, static_argnames=("horizon", "beams"))
def beam_generate(model: TrajectoryModel, start, goal, cons: Constraints, key, z, temperature, kinematics, horizon: int,
                  beams: int, weights=None) -> GenerateResult:  # fmt: skip
    """Beam search from ``start`` to ``goal`` (physical) with latent ``z``; returns the best beam.
    ``weights``: the decoder packed for the compiled CPU step (``cpu_kernel.packed_weights``), or
    None (packed here where the step is used)."""
    norm, decoder, S = model.normalizer, input_major(model.cvae.decoder), beams
    s, g = norm.encode(start), norm.encode(goal)
    ncons = _normalised(cons, norm.mean, norm.scale)
    cache, mean, std = init_beams(decoder, z, s, g, horizon, horizon, S, weights)
    tile = lambda a: jnp.broadcast_to(a, (S, *jnp.shape(a)))  # noqa: E731
    x_t = x_prev = tile(s)
    # all beams start equal: only beam 0's candidates may continue from the first step (the
    # others' scores NEG keep theirs out of the top S; a mask per step was one more op per step)
    score, logp = jnp.zeros(S).at[1:].set(NEG), jnp.zeros(S)
    # with an ancestor table in the cache, each step's samples are written in place, (n, S, d), and
    # the best beam's lineage read from the table at the end; otherwise each beam's own (S, n, d)
    # history, gathered from its parent every step
    lineage = cache.ancestors is not None
    body = jnp.zeros((horizon - 2, S, s.shape[0]) if lineage else (S, horizon - 2, s.shape[0]))
    feasible = jnp.ones(S, bool)
    fused = _cpu_select(kinematics)  # each step's selection as one compiled call

    def predictive(mean, std, x_t, x_prev, j):
        return beam_predictive(mean, std, x_t, x_prev, j, ncons, cons, norm, temperature, kinematics, goal=g,
                               horizon=horizon, candidates=S)  # fmt: skip

    def select(pred, mean, std, x_t, score, j):
        """The top S of the candidates of sample j (drawn from draws[j - 1]): their scores,
        parents, samples, log-densities and feasibility."""
        if fused:
            top_score, index, x, x_logp = select_candidates(draws, pred, mean, std, x_t, score, j, cons, norm,
                                                            goal=g, horizon=horizon, k=S)  # fmt: skip
            parent = index // S
            return top_score, parent, x, x_logp, pred.guided.feasible[parent]
        cand, cand_ok, cand_logp, total = score_predictive(
            draws[j - 1], pred, mean, std, x_t, score, j, cons, norm, kinematics, goal=g, horizon=horizon
        )  # (S, S, d), (S, S), (S, S), (S, S)
        top_score, index = top_k(total.reshape(-1), S)
        x = cand.reshape(-1, cand.shape[-1])[index]
        return top_score, index // S, x, cand_logp.reshape(-1)[index], cand_ok.reshape(-1)[index]

    # Where the candidates are drawn in the selection's call (no bounds), a step's predictive is
    # computed where it is used; otherwise it is carried from the step before (see BeamPredictive).
    # Carried, XLA copied the values it holds unchanged (the model's std, True) into the loop's state.
    carried = not (fused and _known_unbounded(cons))

    def step(state, j):
        cache, mean, std, x_t, x_prev, pred, score, logp, body, feasible = state
        pred = pred if carried else predictive(mean, std, x_t, x_prev, j)
        top_score, parent, x, x_logp, x_ok = select(pred, mean, std, x_t, score, j)
        if lineage:  # j - 1 is in range: an update without .at's bounds check (three ops a step)
            body = jax.lax.dynamic_update_index_in_dim(body, x, j - 1, 0)
        else:
            body = jax.lax.dynamic_update_index_in_dim(body[parent], x, j - 1, 1)
        logp = logp[parent] + x_logp
        feasible = feasible[parent] & x_ok
        cache, mean, std = decode_beams(decoder, cache, x, parent)  # the parents' caches gathered in
        x_prev = x_t[parent]
        pred = predictive(mean, std, x, x_prev, j + 1) if carried else None  # the next step's
        return (cache, mean, std, x, x_prev, pred, top_score, logp, body, feasible), None

    last = horizon - 2  # the last sample is selected but not decoded: its predictive would be the goal's
    draws = jax.vmap(lambda k: step_draws(k, S, S, s.shape[0]))(threefry.split(key, horizon - 2))
    first = predictive(mean, std, x_t, x_prev, 1) if carried else None
    state = (cache, mean, std, x_t, x_prev, first, score, logp, body, feasible)
    state, _ = jax.lax.scan(step, state, jnp.arange(1, last))
    cache, mean, std, x_t, x_prev, pred, score, logp, body, feasible = state
    pred = pred if carried else predictive(mean, std, x_t, x_prev, last)
    score, parent, x, x_logp, x_ok = select(pred, mean, std, x_t, score, last)
    best = jnp.argmax(score)
    logp, feasible, history = logp[parent] + x_logp, feasible[parent] & x_ok, parent[best]
    if lineage:  # sample j (1 .. horizon - 3) is the token at cache position j + 1
        body = jnp.concatenate([body[jnp.arange(last - 1), cache.ancestors[history, 2 : last + 1]], x[best][None]])
    else:
        body = body[history].at[last - 1].set(x[best])
    traj = norm.decode(jnp.concatenate([s[None], body, g[None]]))
    sat = _satisfaction(traj, cons, kinematics)._replace(feasible=feasible[best])
    return GenerateResult(traj, logp[best] - (horizon - 2) * jnp.log(norm.scale).sum(), sat)
