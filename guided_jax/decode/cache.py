"""KV-cached autoregressive decoding: one token per step, an explicit cache pytree.

The decoder's causal self-attention keys and values of every written token are kept in one
array per layer stack, ``(layers, capacity, heads, head_dim)``, written in place with
``dynamic_update_slice``; the cross-attention keys and values onto z are computed once.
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

    keys: Float[Array, "L S H dh"]  # self-attention keys of positions 0 .. length - 1
    values: Float[Array, "L S H dh"]
    context_keys: Float[Array, "L K H dh"]  # cross-attention onto z, computed once
    context_values: Float[Array, "L K H dh"]
    length: Int[Array, ""]  # positions written so far
    previous: Float[Array, " d"]  # the last token written (for velocity features)
    goal: Float[Array, " d"]
    horizon: Int[Array, ""]


def _one_token_attention(block: ResidualAttention, h, keys, values, mask):
    """Residual attention of one query ``h`` (D,) onto ``keys``/``values`` (S, H, dh)."""
    attention = block.attention
    x = block.norm(h) if block.pre_norm else h
    q = attention.query(x).reshape(attention.heads, -1)
    scores = jnp.einsum("hd,shd->hs", q * (1.0 / math.sqrt(q.shape[-1])), keys)
    if mask is not None:
        scores = jnp.where(mask[None], scores, NEG_INF)
    weights = jax.nn.softmax(scores, axis=-1)
    out = attention.out(jnp.einsum("hs,shd->hd", weights, values).reshape(h.shape))
    return h + out if block.pre_norm else block.norm(h + out)


def _features(decoder: Decoder, token, previous, goal, position):
    parts = [token]
    velocity = jnp.zeros_like(token)
    if decoder.velocity_tokens:
        velocity = jnp.where(position >= 2, token - previous, 0.0)
        parts.append(velocity)
    if decoder.goal_offset_tokens:
        parts.append(goal - token)
    return jnp.concatenate(parts), velocity


def _advance(decoder: Decoder, cache: DecoderCache, token, time):
    """Write ``token`` at position ``cache.length``; return the cache and its prediction."""
    p = cache.length
    features, velocity = _features(decoder, token, cache.previous, cache.goal, p)
    h = decoder.embed(features[None], time[None])[0]
    capacity = cache.keys.shape[1]
    visible = jnp.arange(capacity) <= p
    keys, values = cache.keys, cache.values
    for i, layer in enumerate(decoder.layers):
        block = layer.self_attention
        x = block.norm(h) if block.pre_norm else h
        k, v = block.attention.project_kv(x[None])
        keys = jax.lax.dynamic_update_slice(keys, k[None], (i, p, 0, 0))
        values = jax.lax.dynamic_update_slice(values, v[None], (i, p, 0, 0))
        h = _one_token_attention(block, h, keys[i], values[i], visible)
        h = _one_token_attention(layer.cross_attention, h, cache.context_keys[i], cache.context_values[i], None)
        h = layer.mlp(h)
    if decoder.final_norm is not None:
        h = decoder.final_norm(h)
    delta, std = decoder.head(h)
    cache = cache._replace(keys=keys, values=values, length=p + 1, previous=token)
    return cache, token + velocity + delta, std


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
    ctx = [layer.cross_attention.attention.project_kv(context) for layer in decoder.layers]
    zeros = jnp.zeros((layers, capacity, heads, dim // heads))
    horizon = jnp.asarray(horizon)
    cache = DecoderCache(
        keys=zeros, values=zeros, context_keys=jnp.stack([k for k, _ in ctx]),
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
