"""Demonstrations: one episode definition, MJX and MuJoCo C backends, the Dataset file."""

from guided_jax.data.dataset import DEFAULT_SPLIT, Dataset
from guided_jax.data.episodes import EpisodeConfig
from guided_jax.data.generate import BACKENDS, generate_dataset, resolve_backend

__all__ = ["BACKENDS", "DEFAULT_SPLIT", "Dataset", "EpisodeConfig", "generate_dataset", "resolve_backend"]
