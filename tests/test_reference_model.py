"""The benchmark's reference CVAE (stock Equinox layers) computes our CVAE's function on our weights."""

import math
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from guided_jax.model import CVAE, tiny_config
from guided_jax.train.losses import elbo_terms

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import reference_model  # noqa: E402


@pytest.fixture(scope="module")
def pair():
    ours = CVAE(tiny_config(3), key=jax.random.key(0))
    # Non-zero biases and LayerNorm offsets, so that a mis-copied bias cannot hide behind a zero
    # (perturbed with NumPy: one eager jax.random call per leaf would dominate the test's time).
    rng = np.random.default_rng(7)
    perturb = lambda a: jnp.asarray(np.asarray(a) + 0.1 * rng.standard_normal(a.shape), a.dtype)
    ours = jax.tree.map(lambda a: perturb(a) if eqx.is_inexact_array(a) else a, ours)
    return ours, reference_model.from_cvae(ours)


def _close(a, b):
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-5, atol=1e-5)


def test_parameter_counts_match(pair):
    ours, ref = pair
    fresh = eqx.filter_eval_shape(lambda: reference_model.ReferenceCVAE(ours.config, key=jax.random.key(1)))
    shapes = lambda m: [(leaf.shape, leaf.dtype) for leaf in jax.tree.leaves(eqx.filter(m, eqx.is_array))]
    fresh_shapes = [
        (leaf.shape, leaf.dtype) for leaf in jax.tree.leaves(fresh) if isinstance(leaf, jax.ShapeDtypeStruct)
    ]
    assert shapes(ref) == fresh_shapes  # the copy kept the reference's own structure
    assert reference_model.count_parameters(ref) == reference_model.count_parameters(ours)
    assert reference_model.count_parameters(ours) == sum(math.prod(s) for s, _ in fresh_shapes)


def test_same_function_on_same_weights(pair):
    ours, ref = pair
    x = jax.random.normal(jax.random.key(2), (20, 3))
    z = jax.random.normal(jax.random.key(3), (ours.config.num_latents, ours.config.latent_dim))
    valid = jnp.arange(20) < 15

    @eqx.filter_jit
    def outputs(model):
        return (
            model.posterior(x),
            model.posterior(x, valid),
            model.prior(x[0], x[-1], 20),
            model.teacher_forced(x, z),
            elbo_terms(model, x, key=jax.random.key(4)),
        )

    got, want = outputs(ref), outputs(ours)
    assert got[3][0].shape == (18, 3)
    _close(got, want)
