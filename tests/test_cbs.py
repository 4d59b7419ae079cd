"""Constrained beam search (banks by via points met, paper §II-E)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import untrained_ee_model

import guided_jax as gj
from guided_jax.decode.cbs import _bank_select, cbs_generate
from guided_jax.decode.constraints import Constraints
from guided_jax.decode.generate import latent, plain_generate

H = 16


@pytest.fixture(scope="module")
def model():
    return untrained_ee_model(16, H, seed=0)


def test_banks_are_served_round_robin_highest_first():
    total = jnp.array([5.0, 9.0, 1.0, 8.0, 7.0, 6.0, 2.0, 3.0, 4.0, 0.0])
    bank = jnp.array([2, 2, 1, 0, 0, 0, 0, 1, 0, 2])
    valid = jnp.array([True] * 9 + [False])
    index, ok = _bank_select(total, bank, valid, 3, 5)
    # bank 2 best (1), bank 1 best (7), bank 0 best (3), bank 2 next (0), bank 1 next (2)
    np.testing.assert_array_equal(index, [1, 7, 3, 0, 2])
    assert bool(ok.all())
    # a bank that runs out gives its turn to the others: bank 1 empty, bank 2 has one valid entry
    index, ok = _bank_select(total, jnp.array([2, 0, 0, 0, 0, 0, 0, 0, 0, 2]), valid, 3, 4)
    np.testing.assert_array_equal(index, [0, 1, 3, 4])
    # fewer valid candidates than beams: the rest are flagged invalid
    index, ok = _bank_select(total, bank, jnp.arange(10) < 2, 3, 3)
    np.testing.assert_array_equal(index[:2], [1, 0])
    np.testing.assert_array_equal(ok, [True, True, False])


def test_cbs_of_width_one_is_guided_sampling_and_reaches_the_via_point(model):
    m, data = model
    start, goal = jnp.asarray(data.ee[6, 0]), jnp.asarray(data.ee[6, -1])
    via = np.asarray(data.ee[7, 6])
    cons = Constraints.combine(3, [gj.VelocityBounds(-0.5, 0.5), gj.ViaPoint(6, via)])
    z = latent(m, start, goal, jax.random.key(7), jnp.zeros((H, 3)), H, False)
    plain = plain_generate(m, start, goal, cons, jax.random.key(8), z, 1.5, H)
    cbs = cbs_generate(m, start, goal, cons, jax.random.key(8), z, 1.5, None, H, 1)
    np.testing.assert_allclose(cbs.trajectory, plain.trajectory, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(cbs.log_prob, plain.log_prob, rtol=1e-5)
    np.testing.assert_allclose(cbs.trajectory[6], via, atol=1e-6)
    assert bool(cbs.satisfied.via)
    assert np.abs(np.diff(np.asarray(cbs.trajectory[:-1]), axis=0)).max() <= 0.5 + 1e-6


def _problems(data, n):
    starts, goals = jnp.asarray(data.ee[:n, 0]), jnp.asarray(data.ee[:n, -1])
    items = [[gj.ViaPoint(4, data.ee[n + i, 4]), gj.ViaPoint(10, data.ee[n + i, 10])] for i in range(n)]
    cons = [Constraints.combine(3, it) for it in items]
    return starts, goals, cons


def test_cbs_meets_every_via_point_and_vmaps(model):
    m, data = model
    starts, goals, cons = _problems(data, 3)
    keys = jax.random.split(jax.random.key(11), 3)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *cons)
    run = lambda s, g, c, k: gj.generate(m, s, g, c, key=k, horizon=H, beam_size=4, search="cbs")  # noqa: E731
    batched = jax.vmap(run)(starts, goals, stacked, keys)
    assert bool(batched.satisfied.via.all()), batched.satisfied.worst_via
    for i in range(3):
        np.testing.assert_allclose(batched.trajectory[i, [4, 10]], cons[i].via.position, atol=1e-6)
        one = run(starts[i], goals[i], cons[i], keys[i])
        np.testing.assert_allclose(batched.trajectory[i], one.trajectory, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(batched.log_prob[i], one.log_prob, rtol=1e-5)


def test_cbs_is_deterministic_for_a_key(model):
    m, data = model
    starts, goals, cons = _problems(data, 1)
    run = lambda k: gj.generate(m, starts[0], goals[0], cons[0], key=k, horizon=H, beam_size=4, search="cbs")  # noqa: E731
    a, b, c = run(jax.random.key(3)), run(jax.random.key(3)), run(jax.random.key(4))
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
    np.testing.assert_array_equal(a.log_prob, b.log_prob)
    assert not np.allclose(a.trajectory, c.trajectory)


def test_cbs_result_has_the_structure_of_beam_search(model):
    m, data = model
    starts, goals, cons = _problems(data, 1)
    shapes = {
        search: jax.eval_shape(
            lambda k, s=search: gj.generate(m, starts[0], goals[0], cons[0], key=k, horizon=H, beam_size=4, search=s),
            jax.random.key(0),
        )
        for search in ("beam", "cbs")
    }
    assert jax.tree.structure(shapes["beam"]) == jax.tree.structure(shapes["cbs"])
    assert jax.tree.leaves(shapes["beam"]) == jax.tree.leaves(shapes["cbs"])  # shapes and dtypes


def test_cbs_needs_via_points(model):
    m, data = model
    start, goal = jnp.asarray(data.ee[0, 0]), jnp.asarray(data.ee[0, -1])
    with pytest.raises(ValueError, match='search="cbs" needs at least one via point'):
        gj.generate(m, start, goal, [gj.VelocityBounds(-1, 1)], key=jax.random.key(0), horizon=H, search="cbs")
    with pytest.raises(ValueError, match="search must be one of beam, cbs"):
        gj.generate(m, start, goal, key=jax.random.key(0), horizon=H, search="greedy")
