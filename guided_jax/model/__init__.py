"""The transformer CVAE (paper §II-A..C) as Equinox pytrees, its configs and its file format."""

from guided_jax.model.config import (
    CONFIGS,
    ModelConfig,
    kinematic_config,
    named_config,
    paper_config,
    tiny_config,
    wide_heads_config,
)
from guided_jax.model.cvae import CVAE, Decoder, PerceiverEncoder
from guided_jax.model.io import ModelFormatError, load_model, read_header, save_model
from guided_jax.model.trained import SPACES, Normalizer, TrajectoryModel, init_model

__all__ = [
    "CONFIGS",
    "CVAE",
    "SPACES",
    "Decoder",
    "ModelConfig",
    "ModelFormatError",
    "Normalizer",
    "PerceiverEncoder",
    "TrajectoryModel",
    "init_model",
    "kinematic_config",
    "load_model",
    "named_config",
    "paper_config",
    "read_header",
    "save_model",
    "tiny_config",
    "wide_heads_config",
]
