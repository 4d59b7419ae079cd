"""Softmax attention as one Pallas kernel per (example, head), forward and backward, for GPUs.

For the paper's small heads (8 heads of size 2, at most 64 queries and keys) XLA forms the
(H, n, s) score, weight and gradient tensors in GPU memory and makes several passes over them.
Here each program holds one head's whole (n, s) tile in registers: the forward writes only the
output and each row's softmax maximum and sum, and the backward recomputes the weights from
them, so nothing of size n × s touches memory. Products over the head size are
broadcast-multiply-adds (a head of size 2 is far below a tensor-core tile). Queries and keys
are padded to powers of two (padded keys are masked, padded queries dropped).

Layout inside the kernels: (H, dh, n), so each program loads rows of length n. One example per
call (as every module here); ``jax.vmap`` adds the batch to the kernel's grid. Equal to
``attention.attend`` to float32 tolerance, values and gradients (tests run the kernels in
Pallas' interpret mode on CPU).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

MASKED = -1e9  # as attention.NEG_INF: a fully masked row averages its keys, as the plain form does
PADDED = -2e9  # padded keys: weight exactly 0 even in a fully masked row


def _pad_to(n: int) -> int:
    return max(16, 1 << (n - 1).bit_length())


def _scores(q_ref, k_ref, bias_ref, scale, causal, n_pad, s_pad):
    """(n_pad, s_pad) scaled, masked scores of one head (q_ref/k_ref blocks (dh, n)), and where
    they are allowed (a masked score is a constant: no gradient flows through it)."""
    dh = q_ref.shape[0]
    scores = jnp.zeros((n_pad, s_pad), jnp.float32)
    for d in range(dh):
        scores += q_ref[d, :][:, None] * k_ref[d, :][None, :]
    bias = bias_ref[...]
    allowed = bias == 0.0
    if causal:
        row = jax.lax.broadcasted_iota(jnp.int32, (n_pad, s_pad), 0)
        col = jax.lax.broadcasted_iota(jnp.int32, (n_pad, s_pad), 1)
        allowed = allowed & (col <= row)
        bias = jnp.where(col <= row, bias, MASKED)
    return jnp.where(allowed, scores * scale, bias), allowed


def _forward_kernel(q_ref, k_ref, v_ref, bias_ref, o_ref, top_ref, total_ref, *, scale, causal):
    n_pad, s_pad = q_ref.shape[-1], k_ref.shape[-1]
    scores, _ = _scores(q_ref, k_ref, bias_ref, scale, causal, n_pad, s_pad)
    top = jnp.max(scores, axis=1)
    weights = jnp.exp(scores - top[:, None])
    total = jnp.sum(weights, axis=1)
    for d in range(q_ref.shape[0]):
        o_ref[d, :] = jnp.sum(weights * v_ref[d, :][None, :], axis=1) / total
    top_ref[...] = top  # kept apart (not as log-sum-exp): top + log(total) loses log(total) next to MASKED
    total_ref[...] = total


def _backward_kernel(q_ref, k_ref, v_ref, bias_ref, o_ref, top_ref, total_ref, do_ref, dq_ref, dk_ref, dv_ref, *,
                     scale, causal):  # fmt: skip
    n_pad, s_pad, dh = q_ref.shape[-1], k_ref.shape[-1], q_ref.shape[0]
    scores, allowed = _scores(q_ref, k_ref, bias_ref, scale, causal, n_pad, s_pad)
    weights = jnp.exp(scores - top_ref[...][:, None]) / total_ref[...][:, None]
    d_weights = jnp.zeros((n_pad, s_pad), jnp.float32)
    row = jnp.zeros((n_pad,), jnp.float32)
    for d in range(dh):
        do = do_ref[d, :]
        d_weights += do[:, None] * v_ref[d, :][None, :]
        row += do * o_ref[d, :]
        dv_ref[d, :] = jnp.sum(weights * do[:, None], axis=0)
    d_scores = jnp.where(allowed, weights * (d_weights - row[:, None]) * scale, 0.0)
    for d in range(dh):
        dq_ref[d, :] = jnp.sum(d_scores * k_ref[d, :][None, :], axis=1)
        dk_ref[d, :] = jnp.sum(d_scores * q_ref[d, :][:, None], axis=0)


def _spec(dh_or_none, length):
    """Block of one head: (dh, length) of an (H, dh, length) array, or (length,) of (H, length)."""
    if dh_or_none is None:
        return pl.BlockSpec((None, length), lambda h: (h, 0))
    return pl.BlockSpec((None, dh_or_none, length), lambda h: (h, 0, 0))


def _bias_spec(n_pad, s_pad):
    return pl.BlockSpec((n_pad, s_pad), lambda h: (0, 0))


def _compiler_params(tile: int):
    """4 warps for the paper's tiles (64 x 64: 32 floats of each tile per thread), 8 above."""
    from jax.experimental.pallas import triton as plgpu

    return plgpu.CompilerParams(num_warps=4 if tile <= 64 * 64 else 8, num_stages=1)


def _call(kernel, out_shape, in_specs, out_specs, heads, tile: int, interpret):
    """``kernel`` over one program per head; ``tile`` = n_pad * s_pad (sizes the warps)."""
    params = {} if interpret else {"compiler_params": _compiler_params(tile)}
    return pl.pallas_call(kernel, out_shape=out_shape, grid=(heads,), in_specs=in_specs, out_specs=out_specs,
                          interpret=interpret, **params)  # fmt: skip


def _layout(x, length):
    """(n, H, dh) -> (H, dh, length), zero-padded."""
    x = jnp.transpose(x, (1, 2, 0))
    return jnp.pad(x, ((0, 0), (0, 0), (0, length - x.shape[-1])))


def _bias(mask, n, s, n_pad, s_pad):
    """(n_pad, s_pad) additive mask: 0 where allowed, MASKED where masked, PADDED on padded keys."""
    allowed = jnp.ones((n, s), bool) if mask is None else mask
    bias = jnp.where(allowed, 0.0, MASKED).astype(jnp.float32)
    bias = jnp.pad(bias, ((0, n_pad - n), (0, s_pad - s)), constant_values=PADDED)
    return bias


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _fused(q, k, v, mask, causal, interpret):
    return _fused_forward(q, k, v, mask, causal, interpret)[0]


def _fused_forward(q, k, v, mask, causal, interpret):
    (n, heads, dh), s = q.shape, k.shape[0]
    n_pad, s_pad = _pad_to(n), _pad_to(s)
    qt, kt, vt = _layout(q, n_pad), _layout(k, s_pad), _layout(v, s_pad)
    bias = _bias(mask, n, s, n_pad, s_pad)
    kernel = functools.partial(_forward_kernel, scale=1.0 / math.sqrt(dh), causal=causal)
    rows = jax.ShapeDtypeStruct((heads, n_pad), jnp.float32)
    out_t, top, total = _call(
        kernel,
        (jax.ShapeDtypeStruct((heads, dh, n_pad), jnp.float32), rows, rows),
        [_spec(dh, n_pad), _spec(dh, s_pad), _spec(dh, s_pad), _bias_spec(n_pad, s_pad)],
        (_spec(dh, n_pad), _spec(None, n_pad), _spec(None, n_pad)),
        heads,
        n_pad * s_pad,
        interpret,
    )(qt, kt, vt, bias)
    out = jnp.transpose(out_t[..., :n], (2, 0, 1))
    return out, (q, k, v, mask, out_t, top, total)


def _fused_backward(causal, interpret, residuals, d_out):
    q, k, v, mask, out_t, top, total = residuals
    (n, heads, dh), s = q.shape, k.shape[0]
    n_pad, s_pad = _pad_to(n), _pad_to(s)
    kernel = functools.partial(_backward_kernel, scale=1.0 / math.sqrt(dh), causal=causal)
    shape = lambda length: jax.ShapeDtypeStruct((heads, dh, length), jnp.float32)  # noqa: E731
    dq, dk, dv = _call(
        kernel,
        (shape(n_pad), shape(s_pad), shape(s_pad)),
        [_spec(dh, n_pad), _spec(dh, s_pad), _spec(dh, s_pad), _bias_spec(n_pad, s_pad), _spec(dh, n_pad),
         _spec(None, n_pad), _spec(None, n_pad), _spec(dh, n_pad)],
        (_spec(dh, n_pad), _spec(dh, s_pad), _spec(dh, s_pad)),
        heads,
        n_pad * s_pad,
        interpret,
    )(_layout(q, n_pad), _layout(k, s_pad), _layout(v, s_pad), _bias(mask, n, s, n_pad, s_pad), out_t, top, total,
      _layout(d_out, n_pad))  # fmt: skip
    unlayout = lambda x, length: jnp.transpose(x[..., :length], (2, 0, 1))  # noqa: E731
    return unlayout(dq, n), unlayout(dk, s), unlayout(dv, s), None


_fused.defvjp(_fused_forward, _fused_backward)


def fused_attend(q, k, v, mask=None, *, causal: bool = False, interpret: bool = False):
    """Softmax attention of one example, ``q`` (n, H, dh), ``k``/``v`` (s, H, dh), ``mask`` (n, s)
    bool or None (``causal=True``: query i also sees only keys 0 .. i); returns (n, H, dh).
    ``interpret=True`` runs the kernels in Pallas' interpreter (any backend: tests)."""
    if q.shape[-1] != k.shape[-1] or k.shape != v.shape or q.shape[1] != k.shape[1]:
        raise ValueError(f"q (n, H, dh) and k, v (s, H, dh) disagree: {q.shape}, {k.shape}, {v.shape}")
    return _fused(q.astype(jnp.float32), k.astype(jnp.float32), v.astype(jnp.float32), mask, causal, interpret)
