"""A plain reference implementation of ``guided_jax.model.cvae.CVAE`` from stock Equinox layers.

Same architecture, parameter count and function as our CVAE, but built the obvious way:
``eqx.nn.MultiheadAttention`` (separate query/key/value/output projections, per-head ``vmap``),
``eqx.nn.Linear`` / ``eqx.nn.LayerNorm`` / ``eqx.nn.MLP`` / ``eqx.nn.Embedding`` applied to one
vector at a time with ``jax.vmap`` over sequence positions. ``benchmarks/train.py`` times it
against ours; ``from_cvae`` copies our weights in, and ``tests/test_reference_model.py`` checks
that both then compute the same posterior, prior and teacher-forced predictions.

Shapes are for one trajectory (callers ``jax.vmap``), as in ``guided_jax.model.cvae``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from guided_jax.model import attention as ours_attention
from guided_jax.model import cvae as ours
from guided_jax.model.config import ModelConfig


def _gelu_mlp(inp: int, out: int, hidden: int, *, key: PRNGKeyArray) -> eqx.nn.MLP:
    """Linear -> GELU -> Linear (``jax.nn.gelu``, the tanh approximation, as ours)."""
    return eqx.nn.MLP(inp, out, hidden, depth=1, activation=jax.nn.gelu, key=key)


class RefEmbedding(eqx.Module):
    """``W x_t + tau_t`` with a learned positional table over time indices."""

    linear: eqx.nn.Linear
    positions: eqx.nn.Embedding

    def __init__(self, data_dim: int, dim: int, max_horizon: int, *, key: PRNGKeyArray):
        k1, k2 = jax.random.split(key)
        self.linear = eqx.nn.Linear(data_dim, dim, key=k1)
        self.positions = eqx.nn.Embedding(max_horizon, dim, weight=0.02 * jax.random.normal(k2, (max_horizon, dim)))

    def __call__(self, x: Float[Array, "n d"], times: Int[Array, " n"]) -> Float[Array, "n D"]:
        return jax.vmap(self.linear)(x) + jax.vmap(self.positions)(times)


class RefResidualAttention(eqx.Module):
    """``LayerNorm(h + MultiheadAttention(h, context, context))``."""

    attention: eqx.nn.MultiheadAttention
    norm: eqx.nn.LayerNorm

    def __init__(self, dim: int, heads: int, *, key: PRNGKeyArray):
        self.attention = eqx.nn.MultiheadAttention(
            heads, dim, use_query_bias=True, use_key_bias=True, use_value_bias=True, use_output_bias=True, key=key
        )
        self.norm = eqx.nn.LayerNorm(dim)

    def __call__(self, h, context=None, mask=None):
        context = h if context is None else context
        return jax.vmap(self.norm)(h + self.attention(h, context, context, mask))


class RefResidualMLP(eqx.Module):
    """``LayerNorm(h + MLP(h))`` with one GELU hidden layer."""

    mlp: eqx.nn.MLP
    norm: eqx.nn.LayerNorm

    def __init__(self, dim: int, hidden: int, *, key: PRNGKeyArray):
        self.mlp = _gelu_mlp(dim, dim, hidden, key=key)
        self.norm = eqx.nn.LayerNorm(dim)

    def __call__(self, h):
        return jax.vmap(lambda v: self.norm(v + self.mlp(v)))(h)


class RefGaussianHead(eqx.Module):
    """MLP to the mean and ``softplus(raw) + floor`` standard deviation of a diagonal Gaussian."""

    mlp: eqx.nn.MLP
    floor: float = eqx.field(static=True)

    def __init__(self, dim: int, out_dim: int, floor: float, *, key: PRNGKeyArray):
        self.mlp = _gelu_mlp(dim, 2 * out_dim, dim, key=key)
        self.floor = floor

    def __call__(self, h):
        mean, raw = jnp.split(jax.vmap(self.mlp)(h), 2, axis=-1)
        return mean, jax.nn.softplus(raw) + self.floor


class RefPerceiverEncoder(eqx.Module):
    """Latents cross-attend once, then ``depth`` applications of one shared self-attention block."""

    embed: RefEmbedding
    latents: Float[Array, "K D"]
    cross: RefResidualAttention
    cross_mlp: RefResidualMLP
    shared: RefResidualAttention
    shared_mlp: RefResidualMLP
    head: RefGaussianHead
    depth: int = eqx.field(static=True)

    def __init__(self, config: ModelConfig, *, key: PRNGKeyArray):
        keys = jax.random.split(key, 7)
        D, hidden = config.embed_dim, config.mlp_ratio * config.embed_dim
        self.embed = RefEmbedding(config.data_dim, D, config.max_horizon, key=keys[0])
        self.latents = 0.02 * jax.random.normal(keys[1], (config.num_latents, D))
        self.cross = RefResidualAttention(D, config.encoder_heads, key=keys[2])
        self.cross_mlp = RefResidualMLP(D, hidden, key=keys[3])
        self.shared = RefResidualAttention(D, config.encoder_heads, key=keys[4])
        self.shared_mlp = RefResidualMLP(D, hidden, key=keys[5])
        self.head = RefGaussianHead(D, config.latent_dim, 1e-4, key=keys[6])
        self.depth = config.encoder_depth

    def __call__(self, x, times, valid=None):
        inputs = self.embed(x, times)
        mask = None if valid is None else jnp.broadcast_to(valid[None, :], (self.latents.shape[0], x.shape[0]))
        h = self.cross_mlp(self.cross(self.latents, inputs, mask))
        for _ in range(self.depth):
            h = self.shared_mlp(self.shared(h))
        return self.head(h)


class RefDecoderLayer(eqx.Module):
    """Causal self-attention, cross-attention onto z, MLP; each residual and post-LayerNorm."""

    self_attention: RefResidualAttention
    cross_attention: RefResidualAttention
    mlp: RefResidualMLP

    def __init__(self, config: ModelConfig, *, key: PRNGKeyArray):
        k1, k2, k3 = jax.random.split(key, 3)
        D = config.embed_dim
        self.self_attention = RefResidualAttention(D, config.decoder_heads, key=k1)
        self.cross_attention = RefResidualAttention(D, config.decoder_heads, key=k2)
        self.mlp = RefResidualMLP(D, config.mlp_ratio * D, key=k3)

    def __call__(self, h, z_context, causal_mask):
        return self.mlp(self.cross_attention(self.self_attention(h, None, causal_mask), z_context))


class RefDecoder(eqx.Module):
    embed: RefEmbedding
    latent_in: eqx.nn.Linear
    layers: tuple[RefDecoderLayer, ...]
    head: RefGaussianHead

    def __init__(self, config: ModelConfig, *, key: PRNGKeyArray):
        keys = jax.random.split(key, config.decoder_layers + 3)
        D = config.embed_dim
        self.embed = RefEmbedding(config.data_dim, D, config.max_horizon, key=keys[0])
        self.latent_in = eqx.nn.Linear(config.latent_dim, D, key=keys[1])
        self.layers = tuple(RefDecoderLayer(config, key=k) for k in keys[3:])
        self.head = RefGaussianHead(D, config.data_dim, config.min_std, key=keys[2])

    def __call__(self, tokens, times, z):
        n = tokens.shape[0]
        h = self.embed(tokens, times)
        context = jax.vmap(self.latent_in)(z)
        causal = jnp.tril(jnp.ones((n, n), dtype=bool))
        for layer in self.layers:
            h = layer(h, context, causal)
        delta, std = self.head(h)
        return tokens + delta, std


class ReferenceCVAE(eqx.Module):
    """Drop-in for ``CVAE`` in ``guided_jax.train.losses.elbo_terms`` (same three methods)."""

    posterior_net: RefPerceiverEncoder
    prior_net: RefPerceiverEncoder
    decoder: RefDecoder
    config: ModelConfig = eqx.field(static=True)

    def __init__(self, config: ModelConfig, *, key: PRNGKeyArray):
        if config.norm != "post" or config.velocity_tokens or config.goal_offset_tokens:
            raise ValueError(
                "the reference implements the paper's blocks and tokens only (norm='post', no extra tokens)"
            )
        k1, k2, k3 = jax.random.split(key, 3)
        self.posterior_net = RefPerceiverEncoder(config, key=k1)
        self.prior_net = RefPerceiverEncoder(config, key=k2)
        self.decoder = RefDecoder(config, key=k3)
        self.config = config

    def posterior(self, x: Float[Array, "T d"], valid: Bool[Array, " T"] | None = None):
        return self.posterior_net(x, jnp.arange(x.shape[0]), valid)

    def prior(self, start: Float[Array, " d"], goal: Float[Array, " d"], horizon: Int[Array, ""] | int):
        times = jnp.stack([jnp.asarray(0), jnp.asarray(horizon) - 1])
        return self.prior_net(jnp.stack([start, goal]), times)

    def teacher_forced(self, x: Float[Array, "T d"], z: Float[Array, "K m"], inputs: Float[Array, "T d"] | None = None):
        T = x.shape[0]
        inputs = x if inputs is None else inputs
        tokens = jnp.concatenate([inputs[-1:], inputs[: T - 2]])  # [x_T, x_1, ..., x_T-2]
        times = jnp.concatenate([jnp.array([T - 1]), jnp.arange(T - 2)])
        mean, std = self.decoder(tokens, times, z)
        return mean[1:], std[1:]


def count_parameters(model: eqx.Module) -> int:
    """Number of trainable scalars (floating-point array leaves)."""
    return sum(leaf.size for leaf in jax.tree.leaves(eqx.filter(model, eqx.is_inexact_array)))


# --- weight copy: our CVAE -> ReferenceCVAE ---------------------------------------------------


def _linear(ref: eqx.nn.Linear, dense: ours_attention.Dense, rows: slice = slice(None)) -> eqx.nn.Linear:
    return eqx.tree_at(lambda m: (m.weight, m.bias), ref, (dense.weight[rows], dense.bias[rows]))


def _norm(ref: eqx.nn.LayerNorm, norm: ours_attention.LayerNorm) -> eqx.nn.LayerNorm:
    if ref.eps != norm.eps:
        raise ValueError(f"LayerNorm eps differ: reference {ref.eps}, ours {norm.eps}")
    return eqx.tree_at(lambda m: (m.weight, m.bias), ref, (norm.scale, norm.offset))


def _mlp(ref: eqx.nn.MLP, hidden: ours_attention.Dense, out: ours_attention.Dense) -> eqx.nn.MLP:
    return eqx.tree_at(lambda m: m.layers, ref, (_linear(ref.layers[0], hidden), _linear(ref.layers[1], out)))


def _attention(ref: RefResidualAttention, res: ours_attention.ResidualAttention) -> RefResidualAttention:
    """Our ``key_value`` output axis is laid out (2, H, dh): rows [0:D] are keys, [D:2D] values.

    Both implementations split the D features of q, k, v and the output-projection input into
    heads as ``reshape(n, H, dh)`` (feature f of head h at index h * dh + f), so the per-head
    layout needs no permutation.
    """
    att, mha = res.attention, ref.attention
    D = att.query.weight.shape[0]
    if mha.num_heads != att.heads:
        raise ValueError(f"heads differ: reference {mha.num_heads}, ours {att.heads}")
    mha = eqx.tree_at(
        lambda m: (m.query_proj, m.key_proj, m.value_proj, m.output_proj),
        mha,
        (
            _linear(mha.query_proj, att.query),
            _linear(mha.key_proj, att.key_value, slice(0, D)),
            _linear(mha.value_proj, att.key_value, slice(D, 2 * D)),
            _linear(mha.output_proj, att.out),
        ),
    )
    return eqx.tree_at(lambda m: (m.attention, m.norm), ref, (mha, _norm(ref.norm, res.norm)))


def _residual_mlp(ref: RefResidualMLP, res: ours_attention.ResidualMLP) -> RefResidualMLP:
    return eqx.tree_at(lambda m: (m.mlp, m.norm), ref, (_mlp(ref.mlp, res.hidden, res.out), _norm(ref.norm, res.norm)))


def _head(ref: RefGaussianHead, head: ours.GaussianHead) -> RefGaussianHead:
    if ref.floor != head.floor:
        raise ValueError(f"std floors differ: reference {ref.floor}, ours {head.floor}")
    return eqx.tree_at(lambda m: m.mlp, ref, _mlp(ref.mlp, head.hidden, head.out))


def _embedding(ref: RefEmbedding, emb: ours.Embedding) -> RefEmbedding:
    return eqx.tree_at(lambda m: (m.linear, m.positions.weight), ref, (_linear(ref.linear, emb.linear), emb.positions))


def _encoder(ref: RefPerceiverEncoder, enc: ours.PerceiverEncoder) -> RefPerceiverEncoder:
    return eqx.tree_at(
        lambda m: (m.embed, m.latents, m.cross, m.cross_mlp, m.shared, m.shared_mlp, m.head),
        ref,
        (
            _embedding(ref.embed, enc.embed),
            enc.latents,
            _attention(ref.cross, enc.cross),
            _residual_mlp(ref.cross_mlp, enc.cross_mlp),
            _attention(ref.shared, enc.shared),
            _residual_mlp(ref.shared_mlp, enc.shared_mlp),
            _head(ref.head, enc.head),
        ),
    )


def _decoder_layer(ref: RefDecoderLayer, layer: ours.DecoderLayer) -> RefDecoderLayer:
    return eqx.tree_at(
        lambda m: (m.self_attention, m.cross_attention, m.mlp),
        ref,
        (
            _attention(ref.self_attention, layer.self_attention),
            _attention(ref.cross_attention, layer.cross_attention),
            _residual_mlp(ref.mlp, layer.mlp),
        ),
    )


def _decoder(ref: RefDecoder, dec: ours.Decoder) -> RefDecoder:
    return eqx.tree_at(
        lambda m: (m.embed, m.latent_in, m.layers, m.head),
        ref,
        (
            _embedding(ref.embed, dec.embed),
            _linear(ref.latent_in, dec.latent_in),
            tuple(_decoder_layer(r, o) for r, o in zip(ref.layers, dec.layers, strict=True)),
            _head(ref.head, dec.head),
        ),
    )


def from_cvae(cvae: ours.CVAE) -> ReferenceCVAE:
    """A ``ReferenceCVAE`` holding exactly the weights of ``cvae`` (so computing the same function)."""
    ref = eqx.filter_eval_shape(lambda: ReferenceCVAE(cvae.config, key=jax.random.key(0)))
    ref = eqx.tree_at(
        lambda m: (m.posterior_net, m.prior_net, m.decoder),
        ref,
        (
            _encoder(ref.posterior_net, cvae.posterior_net),
            _encoder(ref.prior_net, cvae.prior_net),
            _decoder(ref.decoder, cvae.decoder),
        ),
    )
    leftover = [leaf for leaf in jax.tree.leaves(ref) if isinstance(leaf, jax.ShapeDtypeStruct)]
    if leftover:
        raise RuntimeError(f"{len(leftover)} reference parameters were not copied from the CVAE")
    return ref
