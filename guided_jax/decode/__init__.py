"""Guided decoding (paper §II-D/E): KV-cached sampling, bounds and via points, beam search,
constrained beam search (banks) for via points, and streaming."""

from guided_jax.decode.cache import DecoderCache, decode_step, init_cache, mean_path
from guided_jax.decode.constraints import (
    AccelerationBounds,
    Box,
    Constraints,
    PositionBounds,
    SphereObstacles,
    Spheres,
    VelocityBounds,
    ViaPoint,
    ViaPoints,
)
from guided_jax.decode.generate import GenerateResult, Generator, Satisfaction, generate
from guided_jax.decode.stream import StreamState, StreamStepper, stream_init, stream_step
from guided_jax.decode.truncated import standard_truncated_normal, truncated_normal, truncated_normal_mean

__all__ = [
    "AccelerationBounds",
    "Box",
    "Constraints",
    "DecoderCache",
    "GenerateResult",
    "PositionBounds",
    "Satisfaction",
    "SphereObstacles",
    "Spheres",
    "StreamState",
    "VelocityBounds",
    "ViaPoint",
    "ViaPoints",
    "Generator",
    "StreamStepper",
    "stream_init",
    "stream_step",
    "generate",
    "decode_step",
    "init_cache",
    "mean_path",
    "standard_truncated_normal",
    "truncated_normal",
    "truncated_normal_mean",
]
