"""Constrained beam search (CBS) for via points: paper §II-E, after Post & Vilar (2018),
"Fast lexically constrained decoding with dynamic beam allocation".

What the paper says ("Constrained Beam Search for Brownian bridge"), and how it is read here:

* **Controller.** "We refine the approach by integrating a controller. This addition drives
  the generated trajectory towards the desired outcome, rather than substituting words."
  Post & Vilar force a constraint's token into a hypothesis; here the controller is the
  via-point factor of §II-E multiplied into the decoder's predictive (the Brownian bridge,
  or the Gaussian likelihood, whichever the ``Constraints`` value holds). The bridge mean
  ``x_t + (x_s - x_t) / (s - t)`` is a proportional controller with gain ``1 / (s - t)``
  whose variance vanishes at ``t + 1 = s``, so a controlled sample at the via time lands on
  the via point exactly. "The Transformer decoder only" is the same predictive without the
  via factor. Position, velocity and acceleration bounds truncate both (they are not the
  controller's business).
* **Candidates per beam** (the paper's three rules). A beam whose history "satisfies the
  via-point constraint" gets "a single sample of x_{t+1} using the Transformer decoder
  exclusively". A beam that does not gets "one x_{t+1} sample from the Transformer decoder
  with the controller" and "N_s x_{t+1} samples from the Transformer decoder only"; N_s is
  the beam size S. With fixed shapes every beam proposes S + 1 candidates — slot 0 the
  controlled one, slots 1..S the decoder-only ones — and slots 1..S of satisfied beams are
  masked out. (A satisfied beam has passed every via time, so its slot-0 sample has no via
  factor left: it is the decoder-only sample the paper asks for.)
* **Satisfied.** The paper does not define it numerically. A via point counts as met when
  the sample at its time is within the tolerance that ``GenerateResult.satisfied.via``
  uses (1e-5 + 1e-6 relative, physical units): the two notions of "satisfied" agree. In
  practice only controlled samples at the via time meet it.
* **Banks.** "Bank-0 for trajectories that do not meet the constraint; Bank-1 for
  trajectories that have applied the controller but still do not satisfy the constraint; and
  Bank-2 for trajectories that satisfy the constraint", with the allocation rules: a
  controlled candidate goes to Bank-2 if it satisfies, else Bank-1; a decoder-only candidate
  to Bank-2 if it satisfies, else Bank-0; a satisfied beam's sample to Bank-2. The bank is a
  property of the candidate (how this step's sample was made and what the extended history
  meets), as in those rules. For V via points this generalises Post & Vilar's banks by
  number of constraints met: ``bank = 2 m + c``, m the via points met, c = 1 for a
  controlled candidate that has not met them all; 2V + 1 banks, the top one (all met) is
  the paper's Bank-2 for V = 1.
* **Selection.** "We select the samples iteratively from each bank with the order of Bank-2,
  Bank-1, Bank-0, based on the negative log-likelihood criterion until we have N_s samples in
  total." Read as Post & Vilar's dynamic beam allocation: round robin over the banks, highest
  first, each bank yielding its next-best candidate, a bank that runs out giving its turn to
  the others, until S are chosen. (Filling all of Bank-2, then Bank-1, then Bank-0 would, before
  the via time, keep exactly the S controlled candidates — one per beam — and reduce CBS to
  S independent bridge samples.) The score is the beam search score: the path's
  log-likelihood under the model's predictive, minus the obstacle penalty if obstacles are
  given. Implemented as one ``lax.top_k`` of S per bank over the S·(S + 1) candidates, then an
  interleave of the banks' ranked lists and a stable selection of the first S valid entries.
* **Result.** As in Post & Vilar, the final hypothesis comes from the highest bank reached
  (most via points met), best score within it.

With S = 1 the controlled candidate always wins (its bank is higher), so CBS of width 1 draws
exactly what plain guided sampling draws with the same key (tested). Without active via
points (possible only inside ``jax.vmap``; ``generate`` refuses it otherwise) every beam is
"satisfied" and CBS degenerates to sampling.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp

from guided_jax.decode import threefry
from guided_jax.decode.beam import NEG, score_candidates, top_k
from guided_jax.decode.cache import decode_beams, init_beams
from guided_jax.decode.constraints import Constraints
from guided_jax.decode.generate import GenerateResult, _normalised, _satisfaction, _via_reached
from guided_jax.model.attention import input_major
from guided_jax.model.trained import TrajectoryModel


def _bank_select(total, bank, valid, banks: int, beams: int):
    """Dynamic beam allocation: ``beams`` flat candidate indices taken round robin from the
    banks (highest first), each bank in order of ``total``. Returns indices and validity."""

    def best_of(b):
        _, index = top_k(jnp.where(valid & (bank == b), total, NEG), beams)
        return index, valid[index] & (bank[index] == b)

    index, ok = jax.vmap(best_of)(jnp.arange(banks - 1, -1, -1))  # (banks, S), highest bank first
    index, ok = index.T.reshape(-1), ok.T.reshape(-1)  # round r of every bank, then round r + 1
    pick = jnp.argsort(~ok, stable=True)[:beams]  # the first S valid entries in that order
    return index[pick], ok[pick]


@functools.partial(jax.jit, static_argnames=("horizon", "beams"))
def cbs_generate(model: TrajectoryModel, start, goal, cons: Constraints, key, z, temperature, kinematics, horizon: int,
                 beams: int, weights=None) -> GenerateResult:  # fmt: skip
    """Constrained beam search from ``start`` to ``goal`` (physical) with latent ``z``; the
    best beam of the highest bank. Same arguments and result as ``beam.beam_generate``."""
    norm, decoder, S = model.normalizer, input_major(model.cvae.decoder), beams
    R = S + 1  # candidates per beam: the controlled one, then S from the decoder alone
    V = cons.via.time.shape[0]
    banks = 2 * V + 1
    s, g = norm.encode(start), norm.encode(goal)
    ncons = _normalised(cons, norm.mean, norm.scale)
    free = eqx.tree_at(lambda c: c.via.active, ncons, jnp.zeros_like(ncons.via.active))  # no via factor
    via, n_via = cons.via, cons.via.active.sum()
    cache, mean, std = init_beams(decoder, z, s, g, horizon, horizon, S, weights)
    tile = lambda a: jnp.broadcast_to(a, (S, *jnp.shape(a)))  # noqa: E731
    x_t = x_prev = tile(s)
    score, logp = jnp.zeros(S), jnp.zeros(S)
    body = jnp.zeros((S, horizon - 2, s.shape[0]))
    feasible, met = jnp.ones(S, bool), jnp.zeros((S, V), bool)
    alive = jnp.arange(S) == 0  # all beams start equal: only beam 0 proposes at first
    slot = jnp.arange(R)

    def step(state, inputs):
        cache, mean, std, x_t, x_prev, score, logp, body, feasible, met, alive = state
        j, k = inputs
        if S == 1:  # the controlled candidate uses the step key as plain sampling does
            k_ctrl, k_free = k[None, None], jax.random.fold_in(k, 1)[None, None]
        else:
            keys = threefry.split(k, S * R).reshape(S, R)
            k_ctrl, k_free = keys[:, :1], keys[:, 1:]
        args = (mean, std, x_t, x_prev, score, j)
        reach = dict(goal=g, horizon=horizon)
        controlled = score_candidates(k_ctrl, *args, ncons, cons, norm, temperature, kinematics, **reach)
        decoder_only = score_candidates(k_free, *args, free, cons, norm, temperature, kinematics, **reach)
        cand, cand_ok, cand_logp, total = (jnp.concatenate(pair, axis=1) for pair in zip(controlled, decoder_only))
        # (S, R, d), (S, R), (S, R), (S, R)
        done = met.sum(-1) == n_via  # the parent has met every via point
        due = via.active & (via.time == j)  # (V,)
        hit = due & _via_reached(norm.decode(cand)[:, :, None, :], via.position)  # (S, R, V)
        cand_met = met[:, None] | hit
        count = cand_met.sum(-1)
        controller = (slot == 0)[None] & ~done[:, None]
        bank = 2 * count + (controller & (count < n_via))
        valid = alive[:, None] & ((slot == 0)[None] | ~done[:, None])
        index, alive = _bank_select(total.reshape(-1), bank.reshape(-1), valid.reshape(-1), banks, S)
        parent = index // R
        x = cand.reshape(-1, cand.shape[-1])[index]
        body = body[parent].at[:, j - 1].set(x)
        score = jnp.where(alive, total.reshape(-1)[index], NEG)
        logp = logp[parent] + cand_logp.reshape(-1)[index]
        feasible = feasible[parent] & cand_ok.reshape(-1)[index]
        met = cand_met.reshape(-1, V)[index]
        cache, mean, std = decode_beams(decoder, cache, x, parent)  # the parents' caches gathered in
        return (cache, mean, std, x, x_t[parent], score, logp, body, feasible, met, alive), None

    steps = jnp.arange(1, horizon - 1)
    keys = threefry.split(key, horizon - 2)
    state = (cache, mean, std, x_t, x_prev, score, logp, body, feasible, met, alive)
    state, _ = jax.lax.scan(step, state, (steps, keys))
    _, _, _, _, _, score, logp, body, feasible, met, alive = state
    count = jnp.where(alive, met.sum(-1), -1)
    best = jnp.argmax(jnp.where(count == count.max(), score, 2 * NEG))  # highest bank, then best score
    traj = norm.decode(jnp.concatenate([s[None], body[best], g[None]]))
    sat = _satisfaction(traj, cons, kinematics)._replace(feasible=feasible[best])
    return GenerateResult(traj, logp[best] - (horizon - 2) * jnp.log(norm.scale).sum(), sat)
