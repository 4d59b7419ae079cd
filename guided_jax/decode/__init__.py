"""Guided decoding (paper §II-D/E): KV-cached sampling first; constraints and search follow."""

from guided_jax.decode.cache import DecoderCache, decode_step, init_cache, mean_path
from guided_jax.decode.truncated import standard_truncated_normal, truncated_normal, truncated_normal_mean

__all__ = [
    "DecoderCache",
    "decode_step",
    "init_cache",
    "mean_path",
    "standard_truncated_normal",
    "truncated_normal",
    "truncated_normal_mean",
]
