"""Multi-head attention written as fused einsums, and the residual blocks built on it.

All modules take one unbatched example (a sequence of shape (n, D)); callers ``jax.vmap``.
Heads are small here (8 heads of size 2 in the paper config), where generic modules that
reshape per head are slow: queries, keys and values come from one matrix product, and the
score and mixing einsums run over all heads at once.
"""

from __future__ import annotations

import math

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


def attend(
    q: Float[Array, "n H dh"], k: Float[Array, "s H dh"], v: Float[Array, "s H dh"], mask: Bool[Array, "n s"] | None
) -> Float[Array, "n H dh"]:
    """Softmax attention of every head at once; ``mask[i, j]`` allows query i to see key j.

    The softmax is normalised after mixing the values: dividing the (n, H, dh) output instead
    of the (H, n, s) weights saves one pass over the largest tensor (heads are tiny here).
    """
    scores = jnp.einsum("nhd,shd->hns", q * (1.0 / math.sqrt(q.shape[-1])), k)
    if mask is not None:
        scores = jnp.where(mask[None], scores, NEG_INF)
    weights = jnp.exp(scores - jax.lax.stop_gradient(scores.max(axis=-1, keepdims=True)))
    total = jnp.swapaxes(weights.sum(axis=-1), 0, 1)[..., None]  # (n, H, 1)
    return jnp.einsum("hns,shd->nhd", weights, v) / total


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
        self, x: Float[Array, "n D"], context: Float[Array, "s C"] | None = None, mask: Bool[Array, "n s"] | None = None
    ) -> Float[Array, "n D"]:
        q = self.query(x).reshape(x.shape[0], self.heads, -1)
        k, v = self.project_kv(x if context is None else context)
        return self.out(attend(q, k, v, mask).reshape(x.shape))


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

    def __call__(self, h, context=None, mask=None):
        if self.pre_norm:
            x = self.norm(h)
            return h + self.attention(x, x if context is None else context, mask)
        return self.norm(h + self.attention(h, context, mask))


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
