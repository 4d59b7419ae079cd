"""generate(): bounds on every step, via points, vmap over problems, input checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import untrained_ee_model

from guided_jax.decode.constraints import Constraints
from guided_jax.decode.generate import generate

H = 16


@pytest.fixture(scope="module")
def model():
    return untrained_ee_model(16, H, seed=0)


def test_velocity_and_acceleration_bounds_hold_on_every_step(model):
    m, data = model
    cons = Constraints.create(3, velocity=(-0.02, 0.02), acceleration=(-0.01, 0.01))
    start, goal = jnp.asarray(data.ee[0, 0]), jnp.asarray(data.ee[0, 0]) + 0.1  # goal reachable at these speeds
    keys = jax.random.split(jax.random.key(1), 1000)
    res = jax.vmap(lambda k: generate(m, start, goal, cons, key=k, horizon=H, temperature=2.0))(keys)
    body = np.asarray(res.trajectory[:, :-1])  # the goal itself is given, not generated
    vel, acc = np.diff(body, axis=1), np.diff(np.concatenate([body[:, :1], body], axis=1), n=2, axis=1)
    assert np.abs(vel).max() <= 0.02 + 1e-6
    assert np.abs(acc).max() <= 0.01 + 1e-6
    assert np.isfinite(np.asarray(res.log_prob)).all()


def test_position_box_holds(model):
    m, data = model
    start, goal = jnp.asarray(data.ee[1, 0]), jnp.asarray(data.ee[1, -1])
    lower, upper = jnp.minimum(start, goal) - 0.05, jnp.maximum(start, goal) + 0.05
    cons = Constraints.create(3, position=(lower, upper))
    res = generate(m, start, goal, cons, key=jax.random.key(2), horizon=H, temperature=3.0)
    traj = np.asarray(res.trajectory)
    assert (traj >= np.asarray(lower) - 1e-6).all() and (traj <= np.asarray(upper) + 1e-6).all()
    assert bool(res.satisfied.position) and float(res.satisfied.worst_position) == 0.0


@pytest.mark.parametrize("method", ["bridge", "gaussian"])
def test_via_point_is_reached_at_its_time(model, method):
    m, data = model
    start, goal = jnp.asarray(data.ee[2, 0]), jnp.asarray(data.ee[2, -1])
    via = np.asarray(data.ee[3, 7])
    cons = Constraints.create(3, via_times=[7], via_positions=[via], via_sigma=0.01, via_method=method)
    res = generate(m, start, goal, cons, key=jax.random.key(3), horizon=H)
    np.testing.assert_allclose(np.asarray(res.trajectory[7]), via, atol=1e-6)  # float32 round trip of units
    assert bool(res.satisfied.via)


def test_vmapped_generate_equals_a_loop(model):
    m, data = model
    starts, goals = jnp.asarray(data.ee[:4, 0]), jnp.asarray(data.ee[:4, -1])
    keys = jax.random.split(jax.random.key(4), 4)
    cons = jax.tree.map(
        lambda *x: jnp.stack(x), *[Constraints.create(3, velocity=(-v, v)) for v in (0.05, 0.1, 0.2, 1.0)]
    )
    batched = jax.vmap(lambda s, g, c, k: generate(m, s, g, c, key=k, horizon=H))(starts, goals, cons, keys)
    for i in range(4):
        one = generate(m, starts[i], goals[i], jax.tree.map(lambda x, i=i: x[i], cons), key=keys[i], horizon=H)
        np.testing.assert_allclose(batched.trajectory[i], one.trajectory, rtol=1e-5, atol=1e-6)


def test_demo_posterior_is_used(model):
    m, data = model
    demo = jnp.asarray(data.ee[5])
    a = generate(m, demo[0], demo[-1], key=jax.random.key(5), demo=demo, horizon=H)
    b = generate(m, demo[0], demo[-1], key=jax.random.key(5), horizon=H)
    assert not np.allclose(a.trajectory, b.trajectory)


def test_bad_input_is_reported_before_compilation(model):
    m, _ = model
    with pytest.raises(ValueError, match="start must have shape"):
        generate(m, jnp.zeros(2), jnp.zeros(3), key=jax.random.key(0), horizon=H)
    with pytest.raises(ValueError, match="goal must be finite"):
        generate(m, jnp.zeros(3), jnp.array([0.0, jnp.nan, 0.0]), key=jax.random.key(0), horizon=H)
    with pytest.raises(ValueError, match="lie outside"):
        generate(m, jnp.zeros(3), jnp.zeros(3), Constraints.create(3, via_times=[H], via_positions=[[0, 0, 0]]),
                 key=jax.random.key(0), horizon=H)  # fmt: skip
    with pytest.raises(ValueError, match="lower > upper"):
        Constraints.create(3, velocity=(0.1, -0.1))
    with pytest.raises(ValueError, match="horizon must be an integer"):
        generate(m, jnp.zeros(3), jnp.zeros(3), key=jax.random.key(0), horizon=500)


def test_beam_of_width_one_equals_plain_sampling(model):
    from guided_jax.decode.beam import beam_generate
    from guided_jax.decode.generate import latent, plain_generate

    m, data = model
    start, goal = jnp.asarray(data.ee[6, 0]), jnp.asarray(data.ee[6, -1])
    cons = Constraints.create(3, velocity=(-0.05, 0.05), via_times=[5], via_positions=[data.ee[6, 5]])
    z = latent(m, start, goal, jax.random.key(7), jnp.zeros((H, 3)), H, False)
    plain = plain_generate(m, start, goal, cons, jax.random.key(8), z, 1.5, H)
    beam = beam_generate(m, start, goal, cons, jax.random.key(8), z, 1.5, None, H, 1)
    np.testing.assert_allclose(beam.trajectory, plain.trajectory, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(beam.log_prob, plain.log_prob, rtol=1e-5)


def test_beam_search_avoids_a_sphere_on_the_path(model):
    m, data = model
    start, goal = jnp.asarray(data.ee[0, 0]), jnp.asarray(data.ee[0, -1])
    free = generate(m, start, goal, key=jax.random.key(9), horizon=H, temperature=2.0)
    center = free.trajectory[H // 2]  # a sphere right on the unadapted path
    cons = Constraints.create(3, obstacle_centers=[center], obstacle_radii=[0.05], obstacle_weight=1e4)
    assert not bool(
        generate(m, start, goal, cons, key=jax.random.key(9), horizon=H, temperature=2.0).satisfied.obstacles
    )
    res = generate(m, start, goal, cons, key=jax.random.key(9), horizon=H, beam_size=8, temperature=2.0)
    assert bool(res.satisfied.obstacles), float(res.satisfied.worst_obstacle)
