"""generate(): bounds on every step, via points, vmap over problems, joint limits, one
compiled program per shape, beam-search scores, input checks."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import untrained_ee_model

import guided_jax as gj
from guided_jax.decode.constraints import Box, Constraints
from guided_jax.decode.generate import _generate, _goal_reach, _goal_reach_lines, _joint_range, generate
from guided_jax.model import init_model, tiny_config

H = 16


@pytest.fixture(scope="module")
def model():
    return untrained_ee_model(16, H, seed=0)


@pytest.fixture(scope="module")
def joint_model():
    """A tiny untrained joint-space Panda model (7 joints, identity normalisation: rad)."""
    return init_model(tiny_config(7), space="joint", robot="panda", key=jax.random.key(1))


def _traces() -> int:
    return eqx.debug.get_num_traces(_generate.__wrapped__)


@pytest.mark.parametrize("beams, problems", [(1, 1000), (5, 100)])
def test_velocity_and_acceleration_bounds_hold_on_every_step(model, beams, problems):
    m, data = model
    cons = Constraints.create(3, velocity=(-0.02, 0.02), acceleration=(-0.01, 0.01))
    start, goal = jnp.asarray(data.ee[0, 0]), jnp.asarray(data.ee[0, 0]) + 0.1  # goal reachable at these speeds
    keys = jax.random.split(jax.random.key(1), problems)
    res = jax.vmap(lambda k: generate(m, start, goal, cons, key=k, horizon=H, temperature=2.0, beam_size=beams))(keys)
    # every step, the one into the given goal included (decoding keeps the goal reachable), from rest
    traj = np.asarray(res.trajectory)
    vel, acc = np.diff(traj, axis=1), np.diff(np.concatenate([traj[:, :1], traj], axis=1), n=2, axis=1)
    assert np.abs(vel).max() <= 0.02 + 1e-6
    assert np.abs(acc).max() <= 0.01 + 1e-6
    assert bool(res.satisfied.acceleration.all()) and bool(res.satisfied.velocity.all())
    assert bool(res.satisfied.feasible.all())
    assert np.isfinite(np.asarray(res.log_prob)).all()


def test_goal_reach_interval_ends_where_the_extreme_motions_just_reach_the_goal():
    """From the interval's lower end, full acceleration (capped at the top speed) for the
    remaining steps ends exactly on the goal; from its upper end, full braking does."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        r, x_t, goal = int(rng.integers(1, 30)), rng.normal(size=3), rng.normal(size=3)
        v_hi, a_hi = rng.uniform(0.05, 0.3, 3), rng.uniform(0.01, 0.05, 3)
        v_lo, a_lo = -rng.uniform(0.05, 0.3, 3), -rng.uniform(0.01, 0.05, 3)
        velocity, acceleration = Box(jnp.asarray(v_lo), jnp.asarray(v_hi)), Box(jnp.asarray(a_lo), jnp.asarray(a_hi))
        low, high = _goal_reach(jnp.asarray(x_t), jnp.asarray(goal), r, velocity, acceleration, 32)
        for x_j, a, v_cap, cap in ((low, a_hi, v_hi, np.minimum), (high, a_lo, v_lo, np.maximum)):
            x, u = np.asarray(x_j, np.float64), np.asarray(x_j, np.float64) - x_t
            for _ in range(r):
                u = cap(u + a, v_cap)
                x = x + u
            np.testing.assert_allclose(x, goal, atol=1e-5)
    unbounded = Box(jnp.full(3, -jnp.inf), jnp.full(3, jnp.inf))
    for reach in (_goal_reach, _goal_reach_lines):  # the shortcut without bounds gives what the lines give
        low, high = reach(jnp.zeros(3), jnp.ones(3), 5, unbounded, unbounded, 8)
        assert np.all(np.isneginf(low)) and np.all(np.isposinf(high))
    one_side = Box(jnp.array([-jnp.inf, -jnp.inf, -0.1]), jnp.full(3, jnp.inf))  # one finite bound: the lines
    for remaining in (1, 4):
        args = (jnp.zeros(3), jnp.ones(3), remaining, one_side, unbounded, 8)
        np.testing.assert_array_equal(_goal_reach(*args), _goal_reach_lines(*args))


def test_an_acceleration_bound_alone_still_reaches_a_far_goal(model):
    """The goal is fixed, so the last samples must brake into it: without the reachability
    interval, samples drift at the model's pace and the step into the goal breaks the bound."""
    m, data = model
    cons = Constraints.create(3, acceleration=(-0.004, 0.004))
    start = jnp.asarray(data.ee[0, 0])
    goal = start + jnp.array([0.2, -0.15, 0.1])
    keys = jax.random.split(jax.random.key(3), 200)
    res = jax.vmap(lambda k: generate(m, start, goal, cons, key=k, horizon=H, temperature=2.0))(keys)
    traj = np.asarray(res.trajectory)
    acc = np.diff(np.concatenate([traj[:, :1], traj], axis=1), n=2, axis=1)
    assert np.abs(acc).max() <= 0.004 + 1e-6
    assert bool(res.satisfied.acceleration.all())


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
    """Plain sampling decodes by XLA ops. Beam search of width 1 equals it: exactly where it runs
    the same ops (GPUs, no C++ compiler), to float32 rounding through the compiled CPU step."""
    from guided_jax.decode import cpu_kernel
    from guided_jax.decode.beam import beam_generate
    from guided_jax.decode.generate import latent, plain_generate

    m, data = model
    start, goal = jnp.asarray(data.ee[6, 0]), jnp.asarray(data.ee[6, -1])
    cons = Constraints.create(3, velocity=(-0.05, 0.05), via_times=[5], via_positions=[data.ee[6, 5]])
    z = latent(m, start, goal, jax.random.key(7), jnp.zeros((H, 3)), H, False)
    plain = plain_generate(m, start, goal, cons, jax.random.key(8), z, 1.5, H)
    beam = beam_generate(m, start, goal, cons, jax.random.key(8), z, 1.5, None, H, 1)
    kernel = jax.default_backend() == "cpu" and cpu_kernel.available()
    tolerance = dict(rtol=1e-5, atol=1e-6) if kernel else dict(rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(beam.trajectory, plain.trajectory, **tolerance)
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


def test_a_list_of_items_equals_its_combined_value(model):
    m, data = model
    start, goal = jnp.asarray(data.ee[4, 0]), jnp.asarray(data.ee[4, -1])
    items = [gj.VelocityBounds(-0.3, 0.3), gj.ViaPoint(5, data.ee[4, 5]), gj.PositionBounds(-2.0, 2.0)]
    listed = generate(m, start, goal, items, key=jax.random.key(12), horizon=H)
    combined = generate(m, start, goal, Constraints.combine(3, items), key=jax.random.key(12), horizon=H)
    np.testing.assert_array_equal(listed.trajectory, combined.trajectory)
    np.testing.assert_allclose(listed.trajectory[5], data.ee[4, 5], atol=1e-6)


_KIND_SETS = {
    "none": [],
    "position": [gj.PositionBounds(-0.6, 0.9)],
    "velocity": [gj.VelocityBounds(-0.3, 0.3)],
    "acceleration": [gj.AccelerationBounds(-0.2, 0.2)],
    "via": "via",
    "sphere": "sphere",
    "all": "all",
}


@pytest.mark.parametrize("kinds", list(_KIND_SETS))
@pytest.mark.parametrize("beams, search", [(1, "beam"), (4, "beam"), (3, "cbs")])
def test_a_program_that_knows_the_constraint_kinds_equals_one_that_checks_them(model, kinds, beams, search,
                                                                               monkeypatch):  # fmt: skip
    """generate() compiles for the kinds of constraint present (no run-time cond for what is
    absent); its trajectories equal the program that checks at run time (kinds unknown, as
    under vmap over constraints), for each kind alone, none and all."""
    import importlib

    generate_module = importlib.import_module("guided_jax.decode.generate")
    m, data = model
    start, goal = jnp.asarray(data.ee[2, 0]), jnp.asarray(data.ee[2, -1])
    middle, reach = (start + goal) / 2, float(jnp.linalg.norm(goal - start)) / 2  # a sphere every path crosses
    via, sphere = gj.ViaPoint(6, data.ee[2, 6]), gj.SphereObstacles(middle, 0.5 * reach, weight=1e3)
    items = {"via": [via], "sphere": [sphere], "all": [via, sphere, gj.PositionBounds(-0.6, 0.9),
             gj.VelocityBounds(-0.3, 0.3), gj.AccelerationBounds(-0.2, 0.2)]}.get(kinds, _KIND_SETS[kinds])  # fmt: skip
    if search == "cbs" and not any(isinstance(i, gj.ViaPoint) for i in items):
        items = [*items, via]
    cons = Constraints.combine(3, items)
    run = lambda: generate(m, start, goal, cons, key=jax.random.key(3), horizon=H, beam_size=beams, search=search)  # noqa: E731
    known = run()
    monkeypatch.setattr(generate_module, "_kinds", lambda c: None)
    checked = run()
    for a, b in zip(jax.tree.leaves(known), jax.tree.leaves(checked), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-6, atol=1e-7)


def test_constraint_kinds_are_read_from_concrete_values():
    from guided_jax.decode.constraints import kinds_present

    assert kinds_present(Constraints.create(3)) == frozenset()
    assert kinds_present(Constraints.combine(3, [gj.VelocityBounds(-0.1, 0.1)])) == {"bounds", "motion bounds"}
    assert kinds_present(Constraints.combine(3, [gj.PositionBounds(-1.0, 1.0)])) == {"bounds"}
    spheres = Constraints.combine(3, [gj.SphereObstacles(jnp.zeros(3), 0.1)], max_obstacles=3)
    assert kinds_present(spheres) == {"obstacles"}
    padded = Constraints.combine(3, [gj.ViaPoint(3, jnp.zeros(3))], max_obstacles=2)  # spheres all inactive
    assert kinds_present(padded) == {"via"}
    assert kinds_present(Constraints.combine(3, [], max_via=2)) == frozenset()  # via points all inactive
    assert jax.jit(lambda c: kinds_present(c) is None)(spheres)


def test_new_values_of_the_same_shapes_do_not_retrace(model):
    m, data = model
    calls = []
    for i in range(3):  # different start, goal, bounds, via point and obstacle values; same shapes
        start, goal = jnp.asarray(data.ee[i, 0]), jnp.asarray(data.ee[i, -1])
        items = [gj.VelocityBounds(-0.05 * (i + 1), 0.05 * (i + 1)), gj.ViaPoint(3 + i, data.ee[i + 1, 3 + i])]
        items.append(gj.SphereObstacles(data.ee[i, H // 2], 0.02 * (i + 1), weight=10.0 * (i + 1)))
        calls.append(lambda s=start, g=goal, c=items, i=i: generate(m, s, g, c, key=jax.random.key(i), horizon=H,
                                                                    beam_size=8))  # fmt: skip
    before = _traces()
    calls[0]()
    first = _traces()
    assert first - before <= 1  # 0 if another test compiled this configuration already
    for call in calls[1:]:
        call()
    assert _traces() == first and _generate._cache_size() >= 1


def test_joint_limits_bound_joint_space_models(joint_model):
    m = joint_model
    lower, upper = gj.load_robot("panda").joint_range.T.astype(np.float32)
    mid = jnp.asarray((lower + upper) / 2)
    key = jax.random.key(13)
    free = np.asarray(generate(m, mid, mid, key=key, horizon=H, temperature=3.0, joint_limits=False).trajectory)
    assert ((free < lower) | (free > upper)).any()  # without the limits this model leaves the range
    bounded = generate(m, mid, mid, key=key, horizon=H, temperature=3.0)
    traj = np.asarray(bounded.trajectory)
    assert ((traj >= lower - 1e-6) & (traj <= upper + 1e-6)).all()
    assert bool(bounded.satisfied.position)
    # the caller's bounds intersect with the joint range: tighter below, looser above
    user = [gj.PositionBounds(mid - 0.1, mid + 10.0)]
    traj = np.asarray(generate(m, mid, mid, user, key=key, horizon=H, temperature=3.0).trajectory)
    assert (traj >= np.asarray(mid) - 0.1 - 1e-6).all() and (traj <= upper + 1e-6).all()


def test_padded_joints_of_six_dof_arms_stay_unbounded():
    lower, upper = _joint_range("ur5e", 7)
    limits = gj.load_robot("ur5e").joint_range
    np.testing.assert_allclose(lower[:6], limits[:, 0], rtol=1e-6)
    np.testing.assert_allclose(upper[:6], limits[:, 1], rtol=1e-6)
    assert lower[6] == -np.inf and upper[6] == np.inf


def test_streaming_keeps_joint_limits_and_takes_items(joint_model):
    m = joint_model
    lower, upper = gj.load_robot("panda").joint_range.T.astype(np.float32)
    mid = jnp.asarray((lower + upper) / 2)
    state = gj.stream_init(m, mid, mid, [gj.VelocityBounds(-0.5, 0.5)], key=jax.random.key(14), horizon=H,
                           temperature=3.0)  # fmt: skip
    points = [np.asarray(mid)]
    for _ in range(H - 2):
        state, setpoint = gj.stream_step(m, state, [gj.VelocityBounds(-0.5, 0.5)])
        points.append(np.asarray(setpoint))
    points = np.stack(points)
    assert ((points >= lower - 1e-6) & (points <= upper + 1e-6)).all()
    assert np.abs(np.diff(points, axis=0)).max() <= 0.5 + 1e-6


def test_beam_scores_are_monotone_in_the_penalty(model):
    from guided_jax.decode.beam import OBSTACLE_LOOKAHEAD, score_candidates
    from guided_jax.decode.cache import init_cache
    from guided_jax.decode.constraints import SEARCH_MARGIN
    from guided_jax.decode.generate import _normalised, latent

    m, data = model
    norm, S = m.normalizer, 64
    start, goal = jnp.asarray(data.ee[0, 0]), jnp.asarray(data.ee[0, -1])
    s = norm.encode(start)
    z = latent(m, start, goal, jax.random.key(0), jnp.zeros((H, 3)), H, False)
    _, mean, std = init_cache(m.cvae.decoder, z, s, norm.encode(goal), H, H)
    keys = jax.random.split(jax.random.key(15), S)[None]  # one beam, S candidates
    a = np.asarray(start)
    centre = a + 3 * (np.asarray(norm.decode(mean)) - a)  # ahead on the predicted direction

    def totals(weight, radius):
        cons = Constraints.create(3, obstacle_centers=[centre], obstacle_radii=radius, obstacle_weight=weight)
        ncons = _normalised(cons, norm.mean, norm.scale)
        args = (keys, mean[None], std[None], s[None], s[None], jnp.array([-1.5]), 1, ncons, cons, norm, 2.0, None)
        score = functools.partial(score_candidates, goal=norm.encode(goal), horizon=H)
        cand, _, logp, total = jax.jit(score)(*args)
        return np.asarray(norm.decode(cand[0])), np.asarray(logp[0]), np.asarray(total[0])

    cand, logp, _ = totals(0.0, 1.0)
    # the penalty sees the swept step start -> candidate and the step after it (constant velocity,
    # OBSTACLE_LOOKAHEAD steps here), against the sphere grown by SEARCH_MARGIN
    after = cand + min(H - 3, OBSTACLE_LOOKAHEAD) * (cand - a)
    distance = np.minimum(_segment_distance(a, cand, centre), _segment_distance(cand, after, centre))
    radius = float(np.quantile(distance, 0.3)) / (1 + SEARCH_MARGIN)  # ~30 % of the candidates' steps enter it
    grown = radius * (1 + SEARCH_MARGIN)
    inside, outside = distance < 0.8 * grown, distance > 1.01 * grown  # clear of float32 rounding at the rim
    assert inside.sum() >= 3 and outside.sum() >= 3
    scores = [totals(w, radius)[2] for w in (0.0, 10.0, 100.0, 1000.0, 1e4)]
    np.testing.assert_allclose(scores[0], -1.5 + logp, rtol=1e-6)  # no penalty: beam score + log-density
    for lighter, heavier in zip(scores, scores[1:]):
        assert (heavier[inside] < lighter[inside]).all()
        np.testing.assert_array_equal(heavier[outside], lighter[outside])


def test_carried_intervals_draw_what_per_candidate_intervals_draw(model):
    """Beam search draws from per-beam intervals at both widths (``BeamPredictive``, carried
    between steps); streaming and CBS from each candidate's own interval: the same draws."""
    from guided_jax.decode.beam import beam_predictive, score_draws, score_predictive
    from guided_jax.decode.cache import decode_beams, init_cache, tile_beams
    from guided_jax.decode.generate import _normalised, latent
    from guided_jax.decode.truncated import uniform

    m, data = model
    norm, B, R = m.normalizer, 4, 9
    start, goal = jnp.asarray(data.ee[0, 0]), jnp.asarray(data.ee[0, -1])
    s, g = norm.encode(start), norm.encode(goal)
    z = latent(m, start, goal, jax.random.key(0), jnp.zeros((H, 3)), H, False)
    cache, mean, std = init_cache(m.cvae.decoder, z, s, g, H, H)
    x_t = s + 0.05 * jax.random.normal(jax.random.key(1), (B, 3))
    cache, mean, std = decode_beams(m.cvae.decoder, tile_beams(cache, B), x_t)  # 4 beams, different predictives
    # a sphere on the beams' way (some beams widen their odd candidates) and a velocity bound
    # that cuts into the predictive, about one standard deviation of it each side
    ahead = norm.decode(mean[0])
    cons = Constraints.create(3, velocity=(-0.5, 0.5), obstacle_centers=[np.asarray(ahead)], obstacle_radii=0.05)
    ncons = _normalised(cons, norm.mean, norm.scale)
    u = uniform(jax.random.key(2), (B, R, 3))
    args = (mean, std, x_t, jnp.broadcast_to(s, (B, 3)))
    common = dict(goal=g, horizon=H)
    carried = beam_predictive(*args, 2, ncons, cons, norm, 2.0, None, candidates=R, **common)
    assert carried.wide.any() and not carried.wide.all()
    assert np.isfinite(np.asarray(carried.intervals.a)).any()
    one = jax.jit(lambda: score_predictive(u, carried, mean, std, x_t, jnp.zeros(B), 2, cons, norm, None, **common))()
    other = jax.jit(lambda: score_draws(u, *args, jnp.zeros(B), 2, ncons, cons, norm, 2.0, None, **common))()
    for a, b in zip(one, other, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("search", ["beam", "cbs"])
def test_ancestry_cache_layout_generates_the_same_trajectories(model, search, monkeypatch):
    """Beam search with the ancestry cache layout (``cache.ANCESTRY_CACHE``, meant for GPUs)
    equals the default layout, one problem and vmapped over problems (float32 rounding)."""
    from guided_jax.decode import cache as cache_module

    m, data = model
    start, goal = jnp.asarray(data.ee[0, 0]), jnp.asarray(data.ee[0, -1])
    items = [gj.SphereObstacles(0.5 * (start + goal)[None], jnp.array([0.03]))]
    if search == "cbs":
        items.append(gj.ViaPoint(H // 2, 0.5 * (start + goal) + 0.02, 0.01))
    cons = gj.Constraints.combine(3, items)
    goals = goal + 0.02 * jax.random.normal(jax.random.key(5), (3, 3))
    keys = jax.random.split(jax.random.key(6), 3)

    def run():
        one = generate(m, start, goal, cons, key=jax.random.key(4), beam_size=4, search=search, horizon=H)
        many = jax.vmap(lambda k, g: generate(m, start, g, cons, key=k, beam_size=4, search=search, horizon=H))(
            keys, goals
        )
        return one, many

    try:
        monkeypatch.setattr(cache_module, "CPU_KERNEL", False)  # XLA ops (the compiled CPU step: test_cpu_kernel)
        monkeypatch.setattr(cache_module, "ANCESTRY_CACHE", False)  # the gathered layout, on any backend
        jax.clear_caches()
        default = run()
        monkeypatch.setattr(cache_module, "ANCESTRY_CACHE", True)
        monkeypatch.setattr(cache_module, "ANCESTRY_BF16", False)  # float32 rows (bfloat16: test_decode_cache)
        jax.clear_caches()  # the layout is read when the program is traced
        ancestry = run()
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    for a, b in zip(jax.tree.leaves(default), jax.tree.leaves(ancestry), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-4, atol=1e-5)


def test_materialised_candidates_generate_the_same_trajectories(model, monkeypatch):
    """Beam search with its candidates written to memory before scoring (``beam.MATERIALISE_
    CANDIDATES``, on by default on CPUs) equals the fused program (vmapped calls of the default
    beam-search program equal single calls: ``test_cpu_kernel.py``)."""
    from guided_jax.decode import beam as beam_module

    m, data = model
    start, goal = jnp.asarray(data.ee[0, 0]), jnp.asarray(data.ee[0, -1])
    items = [gj.SphereObstacles(0.5 * (start + goal)[None], jnp.array([0.03])),
             gj.VelocityBounds(jnp.full(3, -0.2), jnp.full(3, 0.2))]  # fmt: skip
    cons = gj.Constraints.combine(3, items)
    results = []
    try:
        for on in (False, True):
            monkeypatch.setattr(beam_module, "MATERIALISE_CANDIDATES", on)
            jax.clear_caches()  # read when the program is traced
            results.append(generate(m, start, goal, cons, key=jax.random.key(4), beam_size=4, horizon=H))
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    for a, b in zip(*map(jax.tree.leaves, results), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-5, atol=1e-6)


def _segment_distance(a, b, c):
    """Distance from ``c`` to each segment ``a -> b`` (broadcasting rows)."""
    ab = b - a
    t = np.clip(((c - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    return np.linalg.norm(a + t[..., None] * ab - c, axis=-1)


BAD_CALLS = [
    (dict(constraints=[gj.PositionBounds([0.0, 0.0], 1.0)]), r"constraints\[0\] \(PositionBounds\).lower has shape"),
    (dict(constraints=Constraints.create(2)), "the model has 3"),
    (dict(constraints="slow"), "constraints must be None, a Constraints value, or a list"),
    (dict(constraints=[gj.ViaPoint(H - 1, [0.0, 0.0, 0.0])]), r"lie outside 1 \.\. 14"),
    (dict(beam_size=0), "beam_size must be a positive integer"),
    (dict(beam_size=2.0), "beam_size must be a positive integer"),
    (dict(search="greedy"), "search must be one of beam, cbs"),
    (dict(temperature=0.0), "temperature must be a positive finite scalar"),
    (dict(temperature=float("nan")), "temperature must be a positive finite scalar"),
    (dict(temperature=float("inf")), "temperature must be a positive finite scalar"),
    (dict(demo=jnp.zeros((H - 1, 3))), r"demo must have shape \(16, 3\)"),
    (dict(demo=jnp.full((H, 3), jnp.nan)), "demo must be finite"),
    (dict(key=0), "key must be one PRNG key"),
    (dict(key=jax.random.split(jax.random.key(0), 2)), "key must be one PRNG key"),
    (dict(joint_limits="yes"), "joint_limits must be True or False"),
    (dict(start=jnp.array([0.0, jnp.inf, 0.0])), "start must be finite"),
    (dict(horizon=2), "horizon must be an integer in 3 .. "),
]


@pytest.mark.parametrize("kwargs,match", BAD_CALLS)
def test_every_bad_argument_is_named_before_compilation(model, kwargs, match):
    m, _ = model
    args = dict(start=jnp.zeros(3), goal=jnp.zeros(3), constraints=None, key=jax.random.key(0), horizon=H) | kwargs
    before = _traces()
    with pytest.raises(ValueError, match=match):
        generate(m, args.pop("start"), args.pop("goal"), args.pop("constraints"), **args)
    assert _traces() == before


def test_streaming_names_bad_arguments(model):
    m, _ = model
    start, goal, key = jnp.zeros(3), jnp.ones(3), jax.random.key(0)
    with pytest.raises(ValueError, match=r"lie outside 1 \.\. 14"):
        gj.stream_init(m, start, goal, [gj.ViaPoint(H - 1, [0.0, 0.0, 0.0])], key=key, horizon=H)
    with pytest.raises(ValueError, match="temperature must be a positive finite scalar"):
        gj.stream_init(m, start, goal, key=key, horizon=H, temperature=-1.0)
    state = gj.stream_init(m, start, goal, key=key, horizon=H)
    with pytest.raises(ValueError, match=r"lie outside 1 \.\. 14"):
        gj.stream_step(m, state, [gj.ViaPoint(H - 1, [0.0, 0.0, 0.0])])
    with pytest.raises(ValueError, match="observed must be finite"):
        gj.stream_step(m, state, observed=jnp.array([0.0, jnp.nan, 0.0]))
    with pytest.raises(ValueError, match=r"constraints\[0\] \(VelocityBounds\).lower has shape"):
        gj.stream_step(m, state, [gj.VelocityBounds([-1.0, -1.0], 1.0)])


def test_batched_obstacle_penalty_equals_the_per_point_penalty():
    cons = Constraints.create(3, obstacle_centers=[[0.1, 0.0, 0.2], [0.0, 0.3, -0.1]], obstacle_radii=[0.3, 0.2],
                              obstacle_weight=100.0, max_obstacles=3)  # fmt: skip
    points = 0.3 * jax.random.normal(jax.random.key(21), (4, 5, 3))
    previous = 0.3 * jax.random.normal(jax.random.key(22), (4, 3))
    per_beam = jax.vmap(cons.obstacles.penalty, in_axes=(0, None))
    reference = jax.vmap(per_beam)(points, previous)
    assert (np.asarray(reference) > 0).any()
    batched = cons.obstacles.penalty(points, previous[:, None])  # (4, 5) at once, as beam search calls it
    np.testing.assert_allclose(batched, reference, rtol=1e-5, atol=1e-6)


def test_a_generator_equals_generate(model):
    """``Generator(model)`` (the model compiled in) gives generate's results, to the rounding that
    folding the weights as constants changes: beam search with a sphere, beam 1 vmapped over
    goals; bad input raises the same errors (one program for both: the rest of generate's paths
    are the same code)."""
    m, data = model
    start, goal = jnp.asarray(data.ee[2, 0]), jnp.asarray(data.ee[2, -1])
    sphere = gj.SphereObstacles(jnp.array([[0.4, 0.0, 0.45]]), jnp.array([0.05]))
    gen = gj.Generator(m)
    key = jax.random.key(11)
    for kwargs in (dict(constraints=[sphere], beam_size=3, temperature=0.5),):
        kwargs = dict(kwargs, horizon=H)
        ours, theirs = gen(start, goal, key=key, **kwargs), generate(m, start, goal, key=key, **kwargs)
        for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs), strict=True):
            np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-5, atol=1e-6)
    goals = goal + 0.02 * jax.random.normal(jax.random.key(12), (3, 3))
    batched = jax.vmap(lambda g: gen(start, g, key=key, horizon=H).trajectory)(goals)
    for g, row in zip(goals, batched, strict=True):
        np.testing.assert_allclose(row, generate(m, start, g, key=key, horizon=H).trajectory, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="beam_size"):
        gen(start, goal, key=key, beam_size=0)
    with pytest.raises(ValueError, match="start must be finite"):
        gen(start.at[0].set(jnp.nan), goal, key=key)
    with pytest.raises(ValueError, match="concrete model"):
        jax.jit(lambda mm: gj.Generator(mm))(m)


@pytest.mark.parametrize("beams", [1, 4])
def test_beam_search_log_prob_is_its_trajectorys_log_density(model, beams):
    """The best beam's log-probability is the model's log-density of the trajectory returned,
    teacher-forced through the whole-prefix decoder: its samples are one lineage, in order, the
    last one chosen without a decoder step of its own (its predictive would be the goal's)."""
    from guided_jax.decode.generate import latent
    from guided_jax.train.losses import gaussian_nll

    m, data = model
    demo = jnp.asarray(data.ee[3])  # the posterior mean: a known latent
    start, goal = demo[0], demo[-1]
    sphere = gj.SphereObstacles(0.5 * (start + goal)[None], jnp.array([0.03]))
    result = generate(m, start, goal, [sphere], key=jax.random.key(21), demo=demo, beam_size=beams, horizon=H)
    z = latent(m, start, goal, jax.random.key(0), demo, H, True)
    x = m.normalizer.encode(result.trajectory)
    mean, std = m.cvae.teacher_forced(x, z)
    density = -gaussian_nll(x[1:-1], mean, std).sum() - (H - 2) * jnp.log(m.normalizer.scale).sum()
    np.testing.assert_allclose(result.log_prob, density, rtol=1e-5, atol=1e-3)


def test_generate_keeps_a_models_arrays_while_it_lives_and_runs_traced(model):
    """generate() flattens a concrete model once, dense layers input-major and without the
    posterior encoder unless a demonstration is given, and keeps that while the model lives; a
    model traced under jit goes the same way, flattened in its trace, with the same results."""
    import gc

    from guided_jax.decode.generate import _flat_model, _flat_models
    from guided_jax.model.attention import Dense

    m, data = model
    start, goal = jnp.asarray(data.ee[4, 0]), jnp.asarray(data.ee[4, -1])
    treedef, leaves = _flat_model(m, False)
    assert _flat_model(m, False)[1] is leaves and len(_flat_model(m, True)[1]) > len(leaves)
    flat = jax.tree.unflatten(treedef, leaves)
    assert flat.cvae.posterior_net is None
    assert not any(isinstance(a, Dense) for a in jax.tree.leaves(flat, is_leaf=lambda a: isinstance(a, Dense)))
    sphere = [gj.SphereObstacles(0.5 * (start + goal)[None], jnp.array([0.03]))]
    kwargs = dict(key=jax.random.key(22), beam_size=3, horizon=H)
    eager = generate(m, start, goal, sphere, **kwargs)
    traced = jax.jit(lambda mm: generate(mm, start, goal, sphere, **kwargs))(m)
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(traced), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-5, atol=1e-6)
    copy = jax.tree.map(jnp.array, m)  # another model object: its own entry, gone with it
    generate(copy, start, goal, sphere, **kwargs)
    key = (id(copy), False)
    assert key in _flat_models
    del copy
    gc.collect()
    assert key not in _flat_models


def test_a_constraints_value_checked_once_is_checked_again_for_another_horizon(model):
    """generate() skips the checks of a Constraints value it has checked for the same horizon
    (kept while the value lives), never those for another horizon; inputs passed as they are
    (float32 arrays) give what converted ones give."""
    m, data = model
    start, goal = jnp.asarray(data.ee[5, 0]), jnp.asarray(data.ee[5, -1])
    cons = Constraints.combine(3, [gj.ViaPoint(10, 0.5 * (start + goal))])
    kept = generate(m, start, goal, cons, key=jax.random.key(23), horizon=H)
    again = generate(m, np.asarray(start, np.float64), np.asarray(goal), cons, key=jax.random.key(23), horizon=H)
    np.testing.assert_array_equal(kept.trajectory, again.trajectory)
    with pytest.raises(ValueError, match="outside 1 .. 6"):
        generate(m, start, goal, cons, key=jax.random.key(23), horizon=8)
