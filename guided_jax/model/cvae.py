"""The transformer CVAE: PerceiverIO posterior and prior, autoregressive Gaussian decoder.

Shapes are for one trajectory (callers ``jax.vmap``); data are normalised, ``d`` wide.

Decoder input order (SPEC §3): tokens ``[x_T, x_1, x_2, ..., x_t]``; the token at input
position i predicts the next sample, so position 0 (the goal) predicts ``x_1`` and position i
(``x_i``) predicts ``x_{i+1}``. ``x_T`` carries the positional embedding of its true time index:
the goal token sets the horizon. The predictive mean is residual on the current token,
``mu_{i+1} = x_i + f(h_i)`` (the goal token's prediction of ``x_1`` is never used).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from guided_jax.model.attention import Dense, LayerNorm, ResidualAttention, ResidualMLP
from guided_jax.model.config import ModelConfig


class Embedding(eqx.Module):
    """``W x_t + tau_t`` with a learned positional table over time indices."""

    linear: Dense
    positions: Float[Array, "Tmax D"]

    def __init__(self, data_dim: int, dim: int, max_horizon: int, *, key: PRNGKeyArray):
        k1, k2 = jax.random.split(key)
        self.linear = Dense(data_dim, dim, key=k1)
        self.positions = 0.02 * jax.random.normal(k2, (max_horizon, dim))

    def __call__(self, x: Float[Array, "n d"], times: Int[Array, " n"]) -> Float[Array, "n D"]:
        return self.linear(x) + self.positions[times]


def _softplus_std(raw, floor):
    return jax.nn.softplus(raw) + floor


class GaussianHead(eqx.Module):
    """A one-hidden-layer MLP to the mean and standard deviation of a diagonal Gaussian."""

    hidden: Dense
    out: Dense
    floor: float = eqx.field(static=True)

    def __init__(self, dim: int, out_dim: int, floor: float, *, key: PRNGKeyArray):
        k1, k2 = jax.random.split(key)
        self.hidden, self.out, self.floor = Dense(dim, dim, key=k1), Dense(dim, 2 * out_dim, key=k2, scale=0.1), floor

    def __call__(self, h):
        mean, raw = jnp.split(self.out(jax.nn.gelu(self.hidden(h))), 2, axis=-1)
        return mean, _softplus_std(raw, self.floor)


class PerceiverEncoder(eqx.Module):
    """PerceiverIO: learned latents cross-attend to the input once, then L applications of
    one *shared* self-attention + MLP block, then Gaussian heads: z ~ N(mu, std²), (K, m)."""

    embed: Embedding
    latents: Float[Array, "K D"]
    cross: ResidualAttention
    cross_mlp: ResidualMLP
    shared: ResidualAttention
    shared_mlp: ResidualMLP
    head: GaussianHead
    final_norm: LayerNorm | None
    depth: int = eqx.field(static=True)

    def __init__(self, config: ModelConfig, *, key: PRNGKeyArray):
        keys = jax.random.split(key, 7)
        D, hidden = config.embed_dim, config.mlp_ratio * config.embed_dim
        self.embed = Embedding(config.data_dim, D, config.max_horizon, key=keys[0])
        self.latents = 0.02 * jax.random.normal(keys[1], (config.num_latents, D))
        pre = config.norm == "pre"
        self.cross = ResidualAttention(D, config.encoder_heads, pre_norm=pre, key=keys[2])
        self.cross_mlp = ResidualMLP(D, hidden, pre_norm=pre, key=keys[3])
        self.shared = ResidualAttention(D, config.encoder_heads, pre_norm=pre, key=keys[4])
        self.shared_mlp = ResidualMLP(D, hidden, pre_norm=pre, key=keys[5])
        self.final_norm = LayerNorm(D) if pre else None
        self.head = GaussianHead(D, config.latent_dim, 1e-4, key=keys[6])
        self.depth = config.encoder_depth

    def __call__(
        self, x: Float[Array, "n d"], times: Int[Array, " n"], valid: Bool[Array, " n"] | None = None
    ) -> tuple[Float[Array, "K m"], Float[Array, "K m"]]:
        """Gaussian over z from the samples ``x`` at time indices ``times``; ``valid`` masks padding."""
        inputs = self.embed(x, times)
        mask = None if valid is None else jnp.broadcast_to(valid[None, :], (self.latents.shape[0], x.shape[0]))
        h = self.cross_mlp(self.cross(self.latents, inputs, mask))
        for _ in range(self.depth):  # one block, applied L times (shared weights)
            h = self.shared_mlp(self.shared(h))
        return self.head(h if self.final_norm is None else self.final_norm(h))


class DecoderLayer(eqx.Module):
    """``RMLP ∘ RCA(·, z) ∘ RCSA``: causal self-attention, cross-attention onto z, MLP."""

    self_attention: ResidualAttention
    cross_attention: ResidualAttention
    mlp: ResidualMLP

    def __init__(self, config: ModelConfig, *, key: PRNGKeyArray):
        k1, k2, k3 = jax.random.split(key, 3)
        D, pre = config.embed_dim, config.norm == "pre"
        self.self_attention = ResidualAttention(D, config.decoder_heads, pre_norm=pre, key=k1)
        self.cross_attention = ResidualAttention(D, config.decoder_heads, pre_norm=pre, key=k2)
        self.mlp = ResidualMLP(D, config.mlp_ratio * D, pre_norm=pre, key=k3)

    def __call__(self, h, z_context):
        return self.mlp(self.cross_attention(self.self_attention(h, causal=True), z_context))


class Decoder(eqx.Module):
    """Autoregressive transformer decoder with Gaussian outputs for the next sample."""

    embed: Embedding
    latent_in: Dense  # z_k (m,) -> (D,): the keys/values the decoder cross-attends to
    layers: tuple[DecoderLayer, ...]
    head: GaussianHead
    final_norm: LayerNorm | None
    velocity_tokens: bool = eqx.field(static=True)
    goal_offset_tokens: bool = eqx.field(static=True)

    def __init__(self, config: ModelConfig, *, key: PRNGKeyArray):
        keys = jax.random.split(key, config.decoder_layers + 3)
        D = config.embed_dim
        features = (1 + config.velocity_tokens + config.goal_offset_tokens) * config.data_dim
        self.embed = Embedding(features, D, config.max_horizon, key=keys[0])
        self.latent_in = Dense(config.latent_dim, D, key=keys[1])
        self.velocity_tokens = config.velocity_tokens
        self.goal_offset_tokens = config.goal_offset_tokens
        self.layers = tuple(DecoderLayer(config, key=k) for k in keys[3:])
        self.head = GaussianHead(D, config.data_dim, config.min_std, key=keys[2])
        self.final_norm = LayerNorm(D) if config.norm == "pre" else None

    def __call__(
        self, tokens: Float[Array, "n d"], times: Int[Array, " n"], z: Float[Array, "K m"]
    ) -> tuple[Float[Array, "n d"], Float[Array, "n d"]]:
        """Predictive mean and std of the sample after each token (full recomputation)."""
        features, velocity = [tokens], 0.0
        if self.velocity_tokens:
            # token p >= 2 also carries x_p - x_{p-1}; the goal (p = 0) and x_1 (p = 1) carry 0
            velocity = jnp.concatenate([jnp.zeros((2, tokens.shape[1])), tokens[2:] - tokens[1:-1]])
            features.append(velocity)
        if self.goal_offset_tokens:
            features.append(tokens[:1] - tokens)  # x_T - x_p: what is left to go (0 for the goal)
        h = self.embed(jnp.concatenate(features, axis=-1), times)
        context = self.latent_in(z)
        for layer in self.layers:
            h = layer(h, context)
        delta, std = self.head(h if self.final_norm is None else self.final_norm(h))
        return tokens + velocity + delta, std  # with velocity tokens: constant-velocity residual


class CVAE(eqx.Module):
    """``q(z | x_1:T)`` (posterior), ``p(z | x_1, x_T)`` (prior), ``p(x_t+1 | x_T, x_1:t, z)``."""

    posterior_net: PerceiverEncoder
    prior_net: PerceiverEncoder
    decoder: Decoder
    config: ModelConfig = eqx.field(static=True)

    def __init__(self, config: ModelConfig, *, key: PRNGKeyArray):
        k1, k2, k3 = jax.random.split(key, 3)
        self.posterior_net = PerceiverEncoder(config, key=k1)
        self.prior_net = PerceiverEncoder(config, key=k2)
        self.decoder = Decoder(config, key=k3)
        self.config = config

    def posterior(self, x: Float[Array, "T d"], valid: Bool[Array, " T"] | None = None):
        """Mean and std (K, m) of q(z | x_1:T); ``valid`` marks the real samples of a padded x."""
        return self.posterior_net(x, jnp.arange(x.shape[0]), valid)

    def prior(self, start: Float[Array, " d"], goal: Float[Array, " d"], horizon: Int[Array, ""] | int):
        """Mean and std (K, m) of p(z | x_1, x_T) for a trajectory of ``horizon`` samples."""
        times = jnp.stack([jnp.asarray(0), jnp.asarray(horizon) - 1])
        return self.prior_net(jnp.stack([start, goal]), times)

    def teacher_forced(self, x: Float[Array, "T d"], z: Float[Array, "K m"], inputs: Float[Array, "T d"] | None = None):
        """Predictions of ``x_2 .. x_T-1`` (mean, std: (T-2, d)) from the prefix ``inputs``
        (default: the true ``x``; training may pass a perturbed copy)."""
        T = x.shape[0]
        inputs = x if inputs is None else inputs
        tokens = jnp.concatenate([inputs[-1:], inputs[: T - 2]])  # [x_T, x_1, ..., x_T-2]
        times = jnp.concatenate([jnp.array([T - 1]), jnp.arange(T - 2)])
        mean, std = self.decoder(tokens, times, z)
        return mean[1:], std[1:]
