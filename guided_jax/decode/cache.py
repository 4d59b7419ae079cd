"""KV-cached autoregressive decoding: one token per step, an explicit cache pytree.

The decoder's causal self-attention keys and values of every written token are kept in one
array per layer, ``(heads, head_dim, capacity)``, written once per token after all layers
with ``dynamic_update_slice`` (each layer attends to the cached positions plus the new token's
own key and value, so the cache is only read in between). Positions come last, so that both
attention products of one query run over contiguous positions (measured 4-5x faster on CPU
than positions before heads, whose small per-head products XLA transposes first); one array
per layer rather than one stack keeps each layer's slice and each beam's gather contiguous
(a stack made XLA copy slices and transpose the beam gather: measured slower). The
cross-attention keys and values onto z are computed once; with one latent (K = 1) its softmax
weight is exactly 1 and the query is skipped.
:func:`decode_step` then costs one token's worth of work per layer, and its output equals
the decoder's full recomputation (``Decoder.__call__``) on the same prefix (tested).

Positions follow the decoder's input order: position 0 holds the goal ``x_T`` (time index
``horizon - 1``); position p >= 1 holds ``x_p`` (1-based sample, time index ``p - 1``) and
predicts ``x_{p+1}``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from guided_jax.model.attention import NEG_INF, ResidualAttention
from guided_jax.model.cvae import Decoder


class DecoderCache(NamedTuple):
    """State of one autoregressive decoding (one trajectory; batch with ``jax.vmap``)."""

    keys: tuple[Float[Array, "H dh S"], ...]  # per layer: keys of positions 0 .. length - 1 (S: capacity)
    values: tuple[Float[Array, "H dh S"], ...]
    context_keys: Float[Array, "L H dh K"]  # cross-attention onto z, computed once
    context_values: Float[Array, "L H dh K"]
    length: Int[Array, ""]  # positions written so far
    previous: Float[Array, " d"]  # the last token written (for velocity features)
    goal: Float[Array, " d"]
    horizon: Int[Array, ""]


def _residual(block: ResidualAttention, h, out):
    return h + out if block.pre_norm else block.norm(h + out)


def _self_attention(block: ResidualAttention, h, x, keys, values, visible, k, v):
    """Causal self-attention of the new token (query from ``x``, the block's input) onto the
    cached ``keys``/``values`` (H, dh, S) where ``visible`` and onto its own ``k``/``v`` (H, dh):
    the cache is only read here, and written once after all layers."""
    attention = block.attention
    q = attention.query(x).reshape(attention.heads, -1) * (1.0 / math.sqrt(k.shape[-1]))
    scores = jnp.where(visible[None], jnp.einsum("hd,hds->hs", q, keys), NEG_INF)  # (H, S)
    own = jnp.sum(q * k, axis=-1)  # (H,)
    top = jnp.maximum(scores.max(axis=-1), own)
    weights, own_weight = jnp.exp(scores - top[:, None]), jnp.exp(own - top)
    total = weights.sum(axis=-1) + own_weight
    mixed = (jnp.einsum("hs,hds->hd", weights, values) + own_weight[:, None] * v) / total[:, None]
    return _residual(block, h, attention.out(mixed.reshape(h.shape)))


def _cross_attention(block: ResidualAttention, h, keys, values):
    """Attention of ``h`` (D,) onto the latent's ``keys``/``values`` (H, dh, K)."""
    attention = block.attention
    if keys.shape[-1] == 1:  # one key: its softmax weight is exactly 1, the query is not needed
        mixed = values[..., 0]
    else:
        x = block.norm(h) if block.pre_norm else h
        q = attention.query(x).reshape(attention.heads, -1)
        scores = jnp.einsum("hd,hdk->hk", q * (1.0 / math.sqrt(q.shape[-1])), keys)
        mixed = jnp.einsum("hk,hdk->hd", jax.nn.softmax(scores, axis=-1), values)
    return _residual(block, h, attention.out(mixed.reshape(h.shape)))


def _features(decoder: Decoder, token, previous, goal, position):
    parts = [token]
    velocity = jnp.zeros_like(token)
    if decoder.velocity_tokens:
        velocity = jnp.where(position >= 2, token - previous, 0.0)
        parts.append(velocity)
    if decoder.goal_offset_tokens:
        parts.append(goal - token)
    return jnp.concatenate(parts), velocity


def _forward(decoder: Decoder, cache: DecoderCache, token, time):
    """The keys and values (per layer (H, dh)) of ``token`` at position ``cache.length`` and
    its prediction (mean, std (d,)); reads the cache only."""
    p = cache.length
    features, velocity = _features(decoder, token, cache.previous, cache.goal, p)
    h = decoder.embed(features[None], time[None])[0]
    visible = jnp.arange(cache.keys[0].shape[-1]) < p  # the positions written before
    new_keys, new_values = [], []
    for i, layer in enumerate(decoder.layers):
        block = layer.self_attention
        x = block.norm(h) if block.pre_norm else h
        k, v = block.attention.project_kv(x[None])  # (1, H, dh) each
        new_keys.append(k[0])
        new_values.append(v[0])
        h = _self_attention(block, h, x, cache.keys[i], cache.values[i], visible, k[0], v[0])
        h = _cross_attention(layer.cross_attention, h, cache.context_keys[i], cache.context_values[i])
        h = layer.mlp(h)
    if decoder.final_norm is not None:
        h = decoder.final_norm(h)
    delta, std = decoder.head(h)
    return tuple(new_keys), tuple(new_values), token + velocity + delta, std


def _write(cache: DecoderCache, new_keys, new_values, token) -> DecoderCache:
    """``cache`` with ``token`` and its keys/values at position ``cache.length``: one
    ``dynamic_update_slice`` per array, unbatched even for beams (under ``vmap`` it would
    become a scatter, which XLA's CPU backend runs as a select over the whole array)."""
    p = cache.length

    def write(a, new):
        return jax.lax.dynamic_update_slice(a, new[..., None], (0,) * (a.ndim - 1) + (p,))

    keys, values = tuple(map(write, cache.keys, new_keys)), tuple(map(write, cache.values, new_values))
    return cache._replace(keys=keys, values=values, length=p + 1, previous=token)


def _advance(decoder: Decoder, cache: DecoderCache, token, time):
    """Write ``token`` at position ``cache.length``; return the cache and its prediction."""
    new_keys, new_values, mean, std = _forward(decoder, cache, token, time)
    return _write(cache, new_keys, new_values, token), mean, std


def init_cache(
    decoder: Decoder,
    z: Float[Array, "K m"],
    start: Float[Array, " d"],
    goal: Float[Array, " d"],
    horizon,
    capacity: int,
) -> tuple[DecoderCache, Float[Array, " d"], Float[Array, " d"]]:
    """Cache holding the goal (position 0) and ``start`` (position 1), and the predictive
    mean and std of ``x_2``. ``capacity`` (static) bounds the positions, at least ``horizon``."""
    layers = len(decoder.layers)
    heads = decoder.layers[0].self_attention.attention.heads
    dim = decoder.embed.positions.shape[-1]
    context = decoder.latent_in(z)
    ctx = [layer.cross_attention.attention.project_kv(context) for layer in decoder.layers]  # (K, H, dh)
    ctx = [(jnp.moveaxis(k, 0, -1), jnp.moveaxis(v, 0, -1)) for k, v in ctx]  # (H, dh, K)
    zeros = jnp.zeros((heads, dim // heads, capacity))
    horizon = jnp.asarray(horizon)
    cache = DecoderCache(
        keys=(zeros,) * layers, values=(zeros,) * layers, context_keys=jnp.stack([k for k, _ in ctx]),
        context_values=jnp.stack([v for _, v in ctx]), length=jnp.asarray(0), previous=goal, goal=goal,
        horizon=horizon,
    )  # fmt: skip
    cache, _, _ = _advance(decoder, cache, goal, horizon - 1)
    return _advance(decoder, cache, start, jnp.asarray(0))


def decode_step(
    decoder: Decoder, cache: DecoderCache, token: Float[Array, " d"]
) -> tuple[DecoderCache, Float[Array, " d"], Float[Array, " d"]]:
    """Append the next sample ``token`` (normalised); return the predictive mean and std of
    the sample after it. The position and time index follow from ``cache.length``."""
    return _advance(decoder, cache, token, cache.length - 1)


# Beams share the latent, goal, horizon and position: only the self-attention history (beam
# axis leading) and the last token are per beam. A beam step then writes each layer's keys and
# values with one dynamic_update_slice of all beams (a shared position, not a scatter), and the
# parent gather copies only those arrays, contiguous slices of one beam each.
BEAM_AXES = DecoderCache(keys=0, values=0, context_keys=None, context_values=None, length=None, previous=0,
                         goal=None, horizon=None)  # fmt: skip


def tile_beams(cache: DecoderCache, beams: int) -> DecoderCache:
    """``beams`` copies of one cache: keys/values (beams, H, dh, S) per layer, previous (beams, d)."""
    tile = lambda a: jnp.broadcast_to(a, (beams, *a.shape))  # noqa: E731
    return cache._replace(keys=jax.tree.map(tile, cache.keys), values=jax.tree.map(tile, cache.values),
                          previous=tile(cache.previous))  # fmt: skip


def select_beams(cache: DecoderCache, parent: Int[Array, " B"]) -> DecoderCache:
    """The beams' caches continued from beams ``parent`` (one gather per per-beam array)."""
    select = lambda a: a[parent]  # noqa: E731
    keys, values = jax.tree.map(select, cache.keys), jax.tree.map(select, cache.values)
    return cache._replace(keys=keys, values=values, previous=select(cache.previous))


def decode_beams(
    decoder: Decoder, cache: DecoderCache, tokens: Float[Array, "B d"]
) -> tuple[DecoderCache, Float[Array, "B d"], Float[Array, "B d"]]:
    """:func:`decode_step` of every beam of a :func:`tile_beams` cache at once."""
    forward = jax.vmap(_forward, in_axes=(None, BEAM_AXES, 0, None))
    new_keys, new_values, mean, std = forward(decoder, cache, tokens, cache.length - 1)
    return _write(cache, new_keys, new_values, tokens), mean, std


def mean_path(
    decoder: Decoder, z: Float[Array, "K m"], start: Float[Array, " d"], goal: Float[Array, " d"], horizon: int
) -> Float[Array, "T d"]:
    """Greedy (predictive-mean) trajectory ``[x_1, ..., x_T]`` by KV-cached steps in ``lax.scan``
    (normalised units; ``horizon`` static). Equals ``train.evaluate.greedy_decode``."""
    cache, mean, _ = init_cache(decoder, z, start, goal, horizon, horizon)

    def step(carry, _):
        cache, token = carry
        cache, mean, _ = decode_step(decoder, cache, token)
        return (cache, mean), token

    (_, last), body = jax.lax.scan(step, (cache, mean), None, length=horizon - 3)
    return jnp.concatenate([start[None], body, last[None], goal[None]])
