"""Constrained ELBO training (paper appendix): losses, Lagrange multipliers, the loop."""

from guided_jax.train.evaluate import greedy_decode, reconstruction_errors
from guided_jax.train.loop import CHECKPOINT_METRICS, TrainConfig, train
from guided_jax.train.losses import elbo_terms, gaussian_nll, kl_diag_gaussians
from guided_jax.train.multipliers import Multipliers, init_multipliers, update_multipliers

__all__ = [
    "CHECKPOINT_METRICS",
    "Multipliers",
    "TrainConfig",
    "elbo_terms",
    "gaussian_nll",
    "greedy_decode",
    "init_multipliers",
    "kl_diag_gaussians",
    "reconstruction_errors",
    "train",
    "update_multipliers",
]
