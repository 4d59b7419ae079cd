"""Hyperparameters of the transformer CVAE; saved with the weights."""

from __future__ import annotations

import dataclasses
from typing import Any


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture of the CVAE (paper §II-A..C). Widths count features, not bytes.

    ``num_latents`` (K) and ``latent_dim`` (m) give z of shape (K, m): the paper's "latent
    vector length of 32" does not say which of the two it means, so both are exposed.
    """

    data_dim: int = 3  # d: 3 for end-effector data, 7 for (padded) joint data
    max_horizon: int = 64  # size of the positional tables: longest trajectory T
    embed_dim: int = 16  # D
    encoder_depth: int = 3  # L applications of the shared self-attention block
    encoder_heads: int = 2
    num_latents: int = 1  # K
    latent_dim: int = 32  # m
    decoder_layers: int = 10
    decoder_heads: int = 8
    mlp_ratio: int = 4  # hidden width of every residual MLP is mlp_ratio * D
    min_std: float = 1e-4  # floor of predicted standard deviations (normalised units)
    # "post": the paper's blocks LayerNorm(h + f(h)); "pre": h + f(LayerNorm(h)) + a final norm.
    norm: str = "post"
    # Decoder tokens also carry x_t - x_{t-1}, and the mean is residual on x_t + (x_t - x_{t-1}).
    velocity_tokens: bool = False
    # Decoder tokens also carry x_T - x_t, the offset to the goal.
    goal_offset_tokens: bool = False

    def __post_init__(self) -> None:
        for name in ("data_dim", "max_horizon", "embed_dim", "encoder_depth", "encoder_heads", "num_latents",
                     "latent_dim", "decoder_layers", "decoder_heads", "mlp_ratio"):  # fmt: skip
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.max_horizon < 3:
            raise ValueError(f"max_horizon must be at least 3, got {self.max_horizon}")
        for name in ("encoder_heads", "decoder_heads"):
            if self.embed_dim % getattr(self, name):
                raise ValueError(f"embed_dim ({self.embed_dim}) must be divisible by {name} ({getattr(self, name)})")
        if self.norm not in ("post", "pre"):
            raise ValueError(f"norm must be 'post' or 'pre', got {self.norm!r}")
        if not self.min_std > 0:
            raise ValueError(f"min_std must be positive, got {self.min_std}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "ModelConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown model config keys {sorted(unknown)}; known: {sorted(known)}")
        return cls(**values)


def paper_config(data_dim: int = 3) -> ModelConfig:
    """The paper's architecture: encoder depth 3, embedding 16, decoder 8 heads x 10 layers."""
    return ModelConfig(data_dim=data_dim)


def wide_heads_config(data_dim: int = 3) -> ModelConfig:
    """The paper's widths with 2 decoder heads of size 8 instead of 8 of size 2 (SPEC §3)."""
    return ModelConfig(data_dim=data_dim, decoder_heads=2)


def kinematic_config(data_dim: int = 3) -> ModelConfig:
    """The paper's architecture with decoder tokens that also carry velocity and goal offset
    (measured to decode far more accurately autoregressively; benchmarks/RESULTS.md)."""
    return ModelConfig(data_dim=data_dim, velocity_tokens=True, goal_offset_tokens=True)


def compact_config(data_dim: int = 3) -> ModelConfig:
    """The ``kinematic`` tokens on a shorter, wider decoder (width 32, 4 layers of 4 heads x 8):
    the shipped pretrained models use it, because it trains and decodes ~2.5x faster per step
    than 10 layers of 8 heads x 2 (benchmarks/RESULTS.md has the comparison)."""
    return ModelConfig(
        data_dim=data_dim, embed_dim=32, decoder_layers=4, decoder_heads=4, encoder_heads=4,
        velocity_tokens=True, goal_offset_tokens=True,
    )  # fmt: skip


def tiny_config(data_dim: int = 3) -> ModelConfig:
    """A small model for tests and quick runs."""
    return ModelConfig(
        data_dim=data_dim, embed_dim=16, encoder_depth=1, encoder_heads=2, num_latents=2, latent_dim=4,
        decoder_layers=2, decoder_heads=2, mlp_ratio=2,
    )  # fmt: skip


CONFIGS = {
    "paper": paper_config,
    "wide": wide_heads_config,
    "kinematic": kinematic_config,
    "compact": compact_config,
    "tiny": tiny_config,
}


def named_config(name: str, data_dim: int) -> ModelConfig:
    if name not in CONFIGS:
        raise ValueError(f"config must be one of {', '.join(CONFIGS)}; got {name!r}")
    return CONFIGS[name](data_dim)
