"""Multi-head attention written as fused einsums, and the residual blocks built on it.

All modules take one unbatched example (a sequence of shape (n, D)); callers ``jax.vmap``.
Heads are small here (8 heads of size 2 in the paper config), where generic modules that
reshape per head are slow: queries, keys and values come from one matrix product, and the
score and mixing einsums run over all heads at once.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray

NEG_INF = -1e9  # large negative instead of -inf keeps fully masked rows free of NaN


class Dense(eqx.Module):
    """Affine map on the last axis of an array of any leading shape."""

    weight: Float[Array, "out inp"]
    bias: Float[Array, " out"]

    def __init__(self, inp: int, out: int, *, key: PRNGKeyArray, scale: float = 1.0):
        bound = scale / math.sqrt(inp)
        self.weight = jax.random.uniform(key, (out, inp), minval=-bound, maxval=bound)
        self.bias = jnp.zeros(out)

    def __call__(self, x: Float[Array, "... inp"]) -> Float[Array, "... out"]:
        return x @ self.weight.T + self.bias


class InputMajorDense(eqx.Module):
    """:class:`Dense` with its weight stored (inp, out), so that ``x @ weight`` needs no transpose."""

    weight: Float[Array, "inp out"]
    bias: Float[Array, " out"]

    def __call__(self, x: Float[Array, "... inp"]) -> Float[Array, "... out"]:
        return x @ self.weight + self.bias


def input_major(tree):
    """``tree`` with every :class:`Dense` replaced by its :class:`InputMajorDense` (same function).

    For loops: inside a ``lax.scan`` body XLA's CPU backend transposed every weight of ``x @ W.T``
    on every iteration (measured: 23 weight transposes per decoding step); transposing once
    before the loop removes them."""
    is_dense = lambda m: isinstance(m, Dense)  # noqa: E731
    return jax.tree.map(lambda m: _input_major(m) if is_dense(m) else m, tree, is_leaf=is_dense)


def _input_major(dense: Dense) -> InputMajorDense:
    """Concrete weights transposed now, even while a program is traced (so that what is built
    from them, such as the CPU step's packed weights, stays concrete)."""
    if isinstance(dense.weight, jax.core.Tracer):
        return InputMajorDense(dense.weight.T, dense.bias)
    with jax.ensure_compile_time_eval():
        return InputMajorDense(dense.weight.T, dense.bias)


class LayerNorm(eqx.Module):
    """LayerNorm over the last axis with learned scale and offset."""

    scale: Float[Array, " D"]
    offset: Float[Array, " D"]
    eps: float = eqx.field(static=True, default=1e-5)

    def __init__(self, dim: int):
        self.scale, self.offset = jnp.ones(dim), jnp.zeros(dim)

    def __call__(self, x: Float[Array, "... D"]) -> Float[Array, "... D"]:
        mean = x.mean(-1, keepdims=True)
        var = jnp.square(x - mean).mean(-1, keepdims=True)
        return (x - mean) * jax.lax.rsqrt(var + self.eps) * self.scale + self.offset


# How attention runs, chosen when a function is traced. On CPU (memory-bound: the (H, n, s)
# tensors are the whole cost for small heads) a hand-written backward and causal blocks pay;
# on a GPU the blocked, hand-differentiated form trained the paper config at 16.7 against 26
# steps/s (H200, session 5), so there it stays the plain masked product under autodiff.
# None: by backend; True/False: forced (benchmarks, tests).
MANUAL_BACKWARD: bool | None = None
CAUSAL_BLOCK: int | None = None  # queries per block of causal_attend; None: 16 on CPU, unblocked elsewhere
CPU_CAUSAL_BLOCK = 16  # measured on CPU: 16 and 8 alike, 32 slower
# One Pallas kernel per (example, head), forward and backward (``fused_attention``): the
# (H, n, s) tensors never reach memory. False: off; True: on (on a non-GPU backend in Pallas'
# interpreter, for tests); None: on GPUs. Off by default outside training: on an H200 it trained
# the paper config 1.18x faster than the eqx reference with per-array parameters (session 11), no
# better than the plain form's 1.17x; the training step sets it (TrainConfig.fused_attention), where
# with one flat parameter vector it gave 3.34-3.46x against 2.91-2.94x on an H100 (session 13).
FUSED_KERNEL: bool | None = False


@contextlib.contextmanager
def fused_kernel(enabled: bool | None) -> Iterator[None]:
    """``FUSED_KERNEL`` set to ``enabled`` inside the block (for code traced there), then restored."""
    global FUSED_KERNEL
    saved, FUSED_KERNEL = FUSED_KERNEL, enabled
    try:
        yield
    finally:
        FUSED_KERNEL = saved


def _on_cpu() -> bool:
    return jax.default_backend() == "cpu"


def _fused() -> bool:
    return jax.default_backend() == "gpu" if FUSED_KERNEL is None else FUSED_KERNEL


def _fused_attend(q, k, v, mask, causal: bool = False):
    from guided_jax.model.fused_attention import fused_attend

    return fused_attend(q, k, v, mask, causal=causal, interpret=jax.default_backend() != "gpu")


def attend(
    q: Float[Array, "n H dh"], k: Float[Array, "s H dh"], v: Float[Array, "s H dh"], mask: Bool[Array, "n s"] | None
) -> Float[Array, "n H dh"]:
    """Softmax attention of every head at once; ``mask[i, j]`` allows query i to see key j.

    On CPU differentiated by a hand-written backward pass (``_attend_backward``) that reuses the
    softmax weights kept from the forward pass: autodiff of the plain forward made several more
    passes over the (H, n, s) tensors (measured on the 2-core CPU, B 256, T 63, 8 heads x 2,
    forward + backward: 57.7-60.1 against 83.3 ms). Elsewhere (``MANUAL_BACKWARD``) the plain
    forward, which normalises after mixing the values (one pass fewer over the weights).
    """
    if _fused():
        return _fused_attend(q, k, v, mask)
    manual = _on_cpu() if MANUAL_BACKWARD is None else MANUAL_BACKWARD
    return _attend(q, k, v, mask) if manual else _attend_plain(q, k, v, mask)


def _softmax_numerator(q, k, mask):
    """``exp(scores - row max)`` (H, n, s) of the scaled, masked scores (masked entries exactly 0)."""
    scores = jnp.einsum("nhd,shd->hns", q * (1.0 / math.sqrt(q.shape[-1])), k)
    if mask is not None:
        scores = jnp.where(mask[None], scores, NEG_INF)
    return jnp.exp(scores - jax.lax.stop_gradient(scores.max(axis=-1, keepdims=True)))


def _attend_plain(q, k, v, mask):
    weights = _softmax_numerator(q, k, mask)
    total = jnp.swapaxes(weights.sum(axis=-1), 0, 1)[..., None]  # (n, H, 1)
    return jnp.einsum("hns,shd->nhd", weights, v) / total


def _attend_forward(q, k, v, mask):
    weights = _softmax_numerator(q, k, mask)
    weights = weights / weights.sum(axis=-1, keepdims=True)  # (H, n, s), kept for the backward pass
    out = jnp.einsum("hns,shd->nhd", weights, v)
    return out, (q, k, v, out, weights)


def _attend_backward(residuals, d_out):
    """Cotangents of q, k, v from the kept softmax ``weights`` W: dV = W^T dO, dW = dO V^T,
    dS = W (dW - rowsum(dO * O)), dQ = dS K / sqrt(dh), dK = dS^T Q / sqrt(dh)."""
    q, k, v, out, weights = residuals
    scale = 1.0 / math.sqrt(q.shape[-1])
    d_v = jnp.einsum("hns,nhd->shd", weights, d_out)
    d_weights = jnp.einsum("nhd,shd->hns", d_out, v)
    row = jnp.einsum("nhd,nhd->hn", d_out, out)[..., None]
    d_scores = weights * (d_weights - row) * scale
    d_q = jnp.einsum("hns,shd->nhd", d_scores, k)
    d_k = jnp.einsum("hns,nhd->shd", d_scores, q)
    return d_q, d_k, d_v, None


_attend = jax.custom_vjp(lambda q, k, v, mask: _attend_forward(q, k, v, mask)[0])
_attend.defvjp(_attend_forward, _attend_backward)


def causal_attend(
    q: Float[Array, "n H dh"], k: Float[Array, "n H dh"], v: Float[Array, "n H dh"]
) -> Float[Array, "n H dh"]:
    """:func:`attend` with the causal mask (query i sees keys 0 .. i). On CPU by blocks of
    ``CPU_CAUSAL_BLOCK`` queries, each attending only to the keys up to its last query: the
    (H, n, n) tensors' blocks above the diagonal are never formed (measured on the 2-core CPU,
    B 256, T 63, 8 heads x 2, forward + backward: 31 against 58 ms for the masked product)."""
    if _fused():
        return _fused_attend(q, k, v, None, causal=True)
    n = q.shape[0]
    block = CAUSAL_BLOCK or (CPU_CAUSAL_BLOCK if _on_cpu() else n)
    blocks = []
    for lo in range(0, n, block):
        hi = min(lo + block, n)
        mask = jnp.arange(lo, hi)[:, None] >= jnp.arange(hi)[None, :]
        blocks.append(attend(q[lo:hi], k[:hi], v[:hi], mask))
    return jnp.concatenate(blocks)


def reference_attention(q, k, v, mask):
    """Plain per-head loop of scaled dot-product attention, for tests."""
    outs = []
    for h in range(q.shape[1]):
        scores = q[:, h] @ k[:, h].T / math.sqrt(q.shape[-1])
        if mask is not None:
            scores = jnp.where(mask, scores, -jnp.inf)
        outs.append(jax.nn.softmax(scores, axis=-1) @ v[:, h])
    return jnp.stack(outs, axis=1)


class MultiHeadAttention(eqx.Module):
    """Self-attention (``context=None``) or cross-attention onto ``context``."""

    query: Dense
    key_value: Dense  # keys and values from one product: (s, 2 * D)
    out: Dense
    heads: int = eqx.field(static=True)

    def __init__(self, dim: int, heads: int, *, context_dim: int | None = None, key: PRNGKeyArray):
        kq, kkv, ko = jax.random.split(key, 3)
        self.query = Dense(dim, dim, key=kq)
        self.key_value = Dense(context_dim or dim, 2 * dim, key=kkv)
        self.out = Dense(dim, dim, key=ko)
        self.heads = heads

    def project_kv(self, context: Float[Array, "s C"]) -> tuple[Float[Array, "s H dh"], Float[Array, "s H dh"]]:
        kv = self.key_value(context).reshape(context.shape[0], 2, self.heads, -1)
        return kv[:, 0], kv[:, 1]

    def __call__(
        self,
        x: Float[Array, "n D"],
        context: Float[Array, "s C"] | None = None,
        mask: Bool[Array, "n s"] | None = None,
        *,
        causal: bool = False,
    ) -> Float[Array, "n D"]:
        """``causal=True`` (self-attention only): query i sees positions 0 .. i (``mask`` unused)."""
        q = self.query(x).reshape(x.shape[0], self.heads, -1)
        k, v = self.project_kv(x if context is None else context)
        mixed = causal_attend(q, k, v) if causal else attend(q, k, v, mask)
        return self.out(mixed.reshape(x.shape))


class ResidualAttention(eqx.Module):
    """Residual attention: RSA, causal RCSA (with a mask) or RCA (with a context).

    ``pre_norm=False`` is the paper's block ``LayerNorm(h + Attention(h, context))``;
    ``pre_norm=True`` is ``h + Attention(LayerNorm(h), context)``, which keeps the scale of the
    residual stream (see ``ModelConfig.norm``).
    """

    attention: MultiHeadAttention
    norm: LayerNorm
    pre_norm: bool = eqx.field(static=True)

    def __init__(self, dim: int, heads: int, *, context_dim: int | None = None, pre_norm: bool = False,
                 key: PRNGKeyArray):  # fmt: skip
        self.attention = MultiHeadAttention(dim, heads, context_dim=context_dim, key=key)
        self.norm = LayerNorm(dim)
        self.pre_norm = pre_norm

    def __call__(self, h, context=None, mask=None, *, causal: bool = False):
        if self.pre_norm:
            x = self.norm(h)
            return h + self.attention(x, x if context is None else context, mask, causal=causal)
        return self.norm(h + self.attention(h, context, mask, causal=causal))


class ResidualMLP(eqx.Module):
    """Residual MLP with one hidden layer (GELU); post- or pre-norm as :class:`ResidualAttention`."""

    hidden: Dense
    out: Dense
    norm: LayerNorm
    pre_norm: bool = eqx.field(static=True)

    def __init__(self, dim: int, hidden: int, *, pre_norm: bool = False, key: PRNGKeyArray):
        k1, k2 = jax.random.split(key)
        self.hidden, self.out, self.norm = Dense(dim, hidden, key=k1), Dense(hidden, dim, key=k2), LayerNorm(dim)
        self.pre_norm = pre_norm

    def __call__(self, h: Float[Array, "n D"]) -> Float[Array, "n D"]:
        if self.pre_norm:
            return h + self.out(jax.nn.gelu(self.hidden(self.norm(h))))
        return self.norm(h + self.out(jax.nn.gelu(self.hidden(h))))
