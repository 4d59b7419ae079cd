"""Streaming: the same trajectory as generate(), measured feedback, changing constraints."""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import untrained_ee_model

import guided_jax as gj
from guided_jax.decode import Constraints, cpu_kernel, generate, regions, stream, stream_init, stream_step

H = 12


@pytest.fixture(scope="module")
def model():
    return untrained_ee_model(8, H, seed=1)


def _stream(m, start, goal, cons, key, beams=1, observe=None):
    state = stream_init(m, start, goal, key=key, beam_size=beams, horizon=H)
    points = [np.asarray(start)]
    for i in range(H - 1):
        state, setpoint = stream_step(m, state, cons, observed=None if observe is None else observe(i, points[-1]))
        points.append(np.asarray(setpoint))
    return np.stack(points), state


@pytest.mark.parametrize("beams", [1, 4])
def test_stream_reproduces_generate(model, beams):
    m, data = model
    start, goal = jnp.asarray(data.ee[0, 0]), jnp.asarray(data.ee[0, -1])
    cons = Constraints.create(3, velocity=(-0.08, 0.08))
    streamed, _ = _stream(m, start, goal, cons, jax.random.key(1), beams)
    whole = generate(m, start, goal, cons, key=jax.random.key(1), horizon=H, beam_size=beams)
    if beams == 1:  # with beams, the stream commits to the best beam of each step (no hindsight)
        np.testing.assert_allclose(streamed, whole.trajectory, rtol=1e-5, atol=1e-6)
    assert np.abs(np.diff(streamed[:-1], axis=0)).max() <= 0.08 + 1e-6
    np.testing.assert_allclose(streamed[-1], goal)


def test_observed_positions_replace_setpoints(model):
    m, data = model
    start, goal = jnp.asarray(data.ee[1, 0]), jnp.asarray(data.ee[1, -1])
    offset = np.array([0.01, 0.0, 0.0], np.float32)
    streamed, _ = _stream(m, start, goal, None, jax.random.key(2), observe=lambda i, last: last + offset if i else None)
    free, _ = _stream(m, start, goal, None, jax.random.key(2))
    assert np.allclose(streamed[1], free[1]) and not np.allclose(streamed[2], free[2])


def test_constraints_change_mid_motion_without_recompiling(model):
    m, data = model
    start, goal = jnp.asarray(data.ee[2, 0]), jnp.asarray(data.ee[2, -1])
    loose, tight = Constraints.create(3, velocity=(-1.0, 1.0)), Constraints.create(3, velocity=(-0.01, 0.01))
    from guided_jax.decode.stream import _step_jit

    state = stream_init(m, start, goal, key=jax.random.key(3), horizon=H)
    points = []
    for i in range(6):
        state, p = stream_step(m, state, loose if i < 3 else tight)
        points.append(np.asarray(p))
        if i == 0:
            compiled = _step_jit._cache_size()
    assert np.abs(np.diff(points[2:], axis=0)).max() <= 0.01 + 1e-6
    assert _step_jit._cache_size() == compiled  # new constraint values, same program


def test_stream_step_under_jit_and_the_stepper_equal_plain_stream_step(model):
    """StreamStepper (the model compiled in as constants) and a traced model give stream_step's setpoints."""
    import equinox as eqx

    m, data = model
    start, goal = jnp.asarray(data.ee[3, 0]), jnp.asarray(data.ee[3, -1])
    cons = Constraints.create(3, velocity=(-0.08, 0.08))
    state = stream_init(m, start, goal, key=jax.random.key(4), beam_size=3, horizon=H)
    step = gj.StreamStepper(m)
    plain_state, stepped_state = state, state
    for tick in range(5):
        observed = None if tick != 2 else jnp.asarray(data.ee[3, 2])
        plain_state, plain = stream_step(m, plain_state, cons, observed)
        stepped_state, stepped = step(stepped_state, cons, observed)
        np.testing.assert_allclose(stepped, plain, rtol=1e-6, atol=1e-7)
    traced = eqx.filter_jit(lambda mm, st: stream_step(mm, st, cons)[1])(m, state)
    np.testing.assert_allclose(traced, stream_step(m, state, cons)[1], rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="velocity|VelocityBounds"):  # checked on a new Constraints value
        step(state, [gj.VelocityBounds(0.1, -0.1)])


def test_stream_step_follows_the_model_it_is_given(model):
    """stream_step keeps the last decoder's packed weights for the compiled step: alternating two
    models, each tick still uses the weights of the model passed (each equals its own stepper)."""
    m, data = model
    other = jax.tree.map(lambda a: a * 1.1 if eqx.is_inexact_array(a) else a, m)
    start, goal = jnp.asarray(data.ee[2, 0]), jnp.asarray(data.ee[2, -1])
    cons = Constraints.create(3)
    state = stream_init(m, start, goal, key=jax.random.key(6), beam_size=3, horizon=H)
    steppers = {id(m): gj.StreamStepper(m), id(other): gj.StreamStepper(other)}
    for _ in range(4):
        for mm in (m, other, m):
            _, plain = stream_step(mm, state, cons)
            _, stepped = steppers[id(mm)](state, cons)
            np.testing.assert_allclose(plain, stepped, rtol=1e-6, atol=1e-7)
        state, _ = stream_step(m, state, cons)
    assert not np.allclose(stream_step(m, state, cons)[1], stream_step(other, state, cons)[1])


def test_a_stepper_that_donates_its_state_streams_the_same_setpoints(model):
    """``donate_state=True`` updates the state in place: the same setpoints, the given state
    consumed (deleted), a copy of it still usable; a non-bool is refused."""
    m, data = model
    start, goal = jnp.asarray(data.ee[4, 0]), jnp.asarray(data.ee[4, -1])
    cons = Constraints.create(3, velocity=(-0.08, 0.08))
    fresh = lambda: stream_init(m, start, goal, key=jax.random.key(5), beam_size=3, horizon=H)  # noqa: E731
    keep, donate = gj.StreamStepper(m), gj.StreamStepper(m, donate_state=True)
    kept, donated = fresh(), fresh()
    spare = jax.tree.map(jnp.copy, donated)
    for tick in range(H - 1):
        kept, a = keep(kept, cons)
        given = donated
        donated, b = donate(donated, cons)
        np.testing.assert_array_equal(a, b)
        if tick == 0:
            assert given.pending.is_deleted()
    np.testing.assert_array_equal(donate(spare, cons)[1], keep(fresh(), cons)[1])
    with pytest.raises(ValueError, match="donate_state"):
        gj.StreamStepper(m, donate_state=1)


def test_steps_past_the_end_return_the_goal_and_keep_the_state(model):
    m, data = model
    start, goal = jnp.asarray(data.ee[4, 0]), jnp.asarray(data.ee[4, -1])
    _, state = _stream(m, start, goal, None, jax.random.key(5), beams=2)
    same = lambda a, b: all(bool(jnp.all(x == y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))  # noqa: E731
    donating = gj.StreamStepper(m, donate_state=True)  # past the end by the step's "no step" position, no cond
    given = jax.tree.map(jnp.copy, state)
    for _ in range(2):
        after, setpoint = stream_step(m, state, None)
        np.testing.assert_allclose(setpoint, goal, rtol=1e-6, atol=1e-6)
        assert same(after, state)
        state = after
        given, setpoint = donating(given, None)
        np.testing.assert_allclose(setpoint, goal, rtol=1e-6, atol=1e-6)
        assert same(given, state)


def _streamed_by_stepper(m, start, goal, cons, donate: bool):
    step = gj.StreamStepper(m, donate_state=donate)
    state = stream_init(m, start, goal, key=jax.random.key(7), beam_size=4, horizon=H)
    points = []
    for _ in range(H - 1):
        state, setpoint = step(state, cons)
        points.append(np.asarray(setpoint))
    return step, state, np.stack(points)


def _tick_cons(data):
    start, goal = jnp.asarray(data.ee[5, 0]), jnp.asarray(data.ee[5, -1])
    near, via = np.asarray(data.ee[5, 5]), np.asarray(data.ee[5, 6])
    cons = Constraints.create(3, velocity=(-0.08, 0.08), obstacle_centers=[near], obstacle_radii=0.02, via_times=[6],
                              via_positions=[via])  # fmt: skip
    return start, goal, cons


@pytest.mark.skipif(not cpu_kernel.available(), reason="needs the CPU kernels")
def test_the_ticks_selection_is_one_call_in_a_program_xla_runs_inline(model, monkeypatch):
    """By default an end-effector model's tick draws, scores and picks its candidates in one
    compiled call (``cpu_kernel.guided_select``), leaving a program of under 1,000 flops (which
    XLA's CPU client runs on the calling thread, not dispatched to a worker), with the setpoints of
    the tick as XLA ops, with a bridge via point, velocity bounds and a sphere."""
    m, data = model
    start, goal, cons = _tick_cons(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fused, state, with_call = _streamed_by_stepper(m, start, goal, cons, donate=True)
    assert not fused.regions  # the call is the one kernel
    args = (state, fused._checked[2], *stream._observation(None, 3), None)
    compiled = fused._step.lower(*args).compile()
    assert cpu_kernel.GUIDED_SELECT_TARGET in compiled.as_text()
    cost = compiled.cost_analysis()
    assert (cost[0] if isinstance(cost, list) else cost)["flops"] < 1000
    monkeypatch.setattr(stream, "CPU_GUIDED_SELECT", False)
    monkeypatch.setattr(stream, "REGIONS", False)
    plain, _, without = _streamed_by_stepper(m, start, goal, cons, donate=True)
    assert not plain.regions
    np.testing.assert_allclose(with_call, without, rtol=1e-5, atol=1e-6)
    _, expected = stream_step(m, stream_init(m, start, goal, key=jax.random.key(3), beam_size=4, horizon=H), cons)
    monkeypatch.setattr(stream, "CPU_GUIDED_SELECT", None)
    _, setpoint = stream_step(m, stream_init(m, start, goal, key=jax.random.key(3), beam_size=4, horizon=H), cons)
    np.testing.assert_allclose(setpoint, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.skipif(not regions.regions_available(), reason="one-kernel regions are a CPU feature")
def test_the_ticks_scoring_runs_as_one_kernel_with_the_same_setpoints(model, monkeypatch):
    """Without the compiled selection call, an end-effector model's tick scores its candidates in
    one XLA kernel (a call tagged ``xla_cpu_small_call`` in the compiled program), with the
    setpoints of the plain tick."""
    monkeypatch.setattr(stream, "CPU_GUIDED_SELECT", False)
    m, data = model
    start, goal, cons = _tick_cons(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback
        fused, state, with_region = _streamed_by_stepper(m, start, goal, cons, donate=True)
    assert fused.regions
    args = (state, fused._checked[2], *stream._observation(None, 3), None)
    assert 'xla_cpu_small_call="true"' in fused._step.lower(*args).compile().as_text()
    monkeypatch.setattr(stream, "REGIONS", False)
    plain, _, without = _streamed_by_stepper(m, start, goal, cons, donate=True)
    assert not plain.regions
    np.testing.assert_allclose(with_region, without, rtol=1e-6, atol=1e-7)


@pytest.mark.skipif(not (regions.regions_available() and cpu_kernel.available()), reason="needs the CPU kernels")
def test_a_tick_that_does_not_compile_with_its_region_falls_back(model, monkeypatch):
    """A region that XLA cannot compile (here: the compiled CPU kernels let into it) is dropped
    with a warning, by the stepper and by stream_step, and the state given survives (donated too)."""
    monkeypatch.setattr(stream, "CPU_GUIDED_SELECT", False)
    m, data = model
    start, goal = jnp.asarray(data.ee[6, 0]), jnp.asarray(data.ee[6, -1])
    cons = Constraints.create(3, obstacle_centers=[list(np.asarray(data.ee[6, 5]))], obstacle_radii=0.02)
    monkeypatch.setattr(stream, "REGIONS", False)
    _, _, expected = _streamed_by_stepper(m, start, goal, cons, donate=True)
    state = stream_init(m, start, goal, key=jax.random.key(7), beam_size=5, horizon=H)  # a beam size not yet traced
    _, expected_plain = stream_step(m, state, cons)
    monkeypatch.setattr(stream, "REGIONS", True)
    monkeypatch.setattr(regions, "tracing", lambda: False)  # custom calls then go into the region
    monkeypatch.setattr(stream, "_regions_failed", False)
    with pytest.warns(UserWarning, match="one-kernel region"):
        fell_back, _, streamed = _streamed_by_stepper(m, start, goal, cons, donate=True)
    assert not fell_back.regions
    np.testing.assert_allclose(streamed, expected, rtol=1e-6, atol=1e-7)
    with pytest.warns(UserWarning, match="one-kernel region"):
        _, setpoint = stream_step(m, state, cons)
    assert stream._regions_failed
    np.testing.assert_allclose(setpoint, expected_plain, rtol=1e-6, atol=1e-7)


def test_regions_follow_their_switch_the_model_space_and_the_jaxlib(model, monkeypatch):
    """Regions by default for end-effector models only (without the compiled selection call, which
    replaces them); REGIONS=False turns them off, True on for any model; never before jaxlib 0.10
    or off the CPU."""
    import types

    import jaxlib

    m, _ = model
    assert not stream._regions_wanted(m)  # the compiled selection (where it builds) or no CPU
    monkeypatch.setattr(stream, "CPU_GUIDED_SELECT", False)
    joint = types.SimpleNamespace(space="joint")  # only the space is read
    on_cpu = jax.default_backend() == "cpu"
    assert stream._regions_wanted(m) is on_cpu and not stream._regions_wanted(joint)
    monkeypatch.setattr(stream, "REGIONS", True)
    assert stream._regions_wanted(joint) is on_cpu
    monkeypatch.setattr(stream, "REGIONS", False)
    assert not stream._regions_wanted(m)
    monkeypatch.setattr(stream, "REGIONS", None)
    monkeypatch.setattr(jaxlib, "__version__", "0.9.2")
    assert not regions.regions_available() and not stream._regions_wanted(m)


def test_stream_step_keeps_a_models_leaves_while_it_lives_and_runs_traced(model):
    """``stream_step`` flattens a concrete model once and checks a ``Constraints`` value once (each
    kept by id while it lives, dropped with it), and still takes traced ones: under ``jax.jit`` it
    gives the eager setpoints."""
    import gc

    from guided_jax.decode.generate import _prepared_values  # shared with generate

    m, data = model
    start, goal, cons = _tick_cons(data)
    copy = jax.tree.map(lambda a: a + 0, m)  # the same weights, another object
    state = stream_init(copy, start, goal, key=jax.random.key(3), beam_size=4, horizon=H)
    after, setpoint = stream_step(copy, state, cons)
    assert (id(copy),) in stream._flat_models
    again, twice = stream_step(copy, state, cons)  # from the kept leaves
    np.testing.assert_array_equal(twice, setpoint)
    traced_after, traced = jax.jit(lambda m, s, c: stream_step(m, s, c))(copy, state, cons)  # none of them kept
    np.testing.assert_allclose(traced, setpoint, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(traced_after.pending, after.pending, rtol=1e-6, atol=1e-7)
    key, checked = (id(copy),), (id(cons), 3, H, None)
    assert checked in _prepared_values  # the constraints checked once, kept while they live
    del copy, state, after, again, traced_after, cons
    gc.collect()
    assert key not in stream._flat_models and checked not in _prepared_values
