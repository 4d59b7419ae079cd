"""Exact truncated-Gaussian sampling: inside its interval, with the truncated-normal moments."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from guided_jax.decode import threefry
from guided_jax.decode.truncated import standard_truncated_normal, truncated_normal, truncated_normal_mean

INF = np.inf
CASES = [  # standardised bounds: central, one-sided, narrow, far tails on both sides
    (-1.0, 1.0), (0.5, 2.0), (-INF, -1.0), (1.5, INF), (1.0, 1.01), (8.0, 9.0), (-30.0, -29.0),
    (20.0, INF), (-INF, -12.0), (-INF, INF), (-0.2, 40.0),
]  # fmt: skip


def _numeric_moments(a, b):
    lo, hi = max(a, -60.0), min(b, 60.0)
    x = np.linspace(lo, hi, 400_001)
    logw = -0.5 * x**2
    w = np.exp(logw - logw.max())
    mean = np.trapezoid(x * w, x) / np.trapezoid(w, x)
    var = np.trapezoid((x - mean) ** 2 * w, x) / np.trapezoid(w, x)
    return mean, var


@pytest.mark.parametrize("a,b", CASES)
def test_mean_formula_matches_numerical_integration(a, b):
    mean = truncated_normal_mean(jnp.float32(0), jnp.float32(1), jnp.float32(a), jnp.float32(b))
    ref_mean, _ = _numeric_moments(a, b)
    assert float(mean) == pytest.approx(ref_mean, abs=1e-4 * max(1.0, abs(ref_mean)))


@pytest.mark.parametrize("a,b", CASES)
def test_samples_stay_inside_and_match_moments(a, b):
    n = 100_000
    lower, upper = jnp.full(n, a, jnp.float32), jnp.full(n, b, jnp.float32)
    x = np.asarray(jax.jit(standard_truncated_normal)(jax.random.key(0), lower, upper))
    assert np.isfinite(x).all()
    assert (x >= a).all() and (x <= b).all()
    mean, var = _numeric_moments(a, b)  # float64 integration of the truncated density
    assert abs(x.mean() - mean) < 5 * np.sqrt(var / n) + 1e-5 * max(1.0, abs(mean))
    assert x.var() == pytest.approx(var, rel=0.05)


def test_scaled_and_shifted_per_dimension():
    mean, std = jnp.array([0.0, 5.0, -2.0]), jnp.array([1.0, 0.1, 3.0])
    lower, upper = jnp.array([-0.5, 5.5, -INF]), jnp.array([0.5, INF, -10.0])
    keys = jax.random.split(jax.random.key(1), 20_000)
    x = np.asarray(jax.vmap(lambda k: truncated_normal(k, mean, std, lower, upper))(keys))
    assert ((x >= np.asarray(lower)) & (x <= np.asarray(upper))).all()
    expected = truncated_normal_mean(mean, std, lower, upper)
    np.testing.assert_allclose(x.mean(0), expected, rtol=0.02, atol=0.01)


def _float64_quantile(log_p):
    """x with log Phi(x) = log_p by float64 Newton's method (the reference)."""
    from scipy.special import log_ndtr as log_ndtr64
    from scipy.special import ndtri as ndtri64

    x = ndtri64(np.exp(np.maximum(log_p, -700.0)))
    for _ in range(60):
        log_cdf = log_ndtr64(x)
        x = x - (log_cdf - log_p) / np.exp(-0.5 * x**2 - 0.5 * np.log(2 * np.pi) - log_cdf)
    return x


def test_quantile_is_float32_accurate_above_and_in_the_deep_tail():
    from guided_jax.decode.truncated import _quantile

    log_p = -np.concatenate([np.geomspace(0.6931, 29.99, 4000), np.geomspace(30.0, 2000.0, 1000)]).astype(np.float32)
    x = np.asarray(jax.jit(_quantile)(jnp.asarray(log_p)), np.float64)
    truth = _float64_quantile(log_p.astype(np.float64))
    assert (np.abs(x - truth) / np.maximum(np.abs(truth), 1.0)).max() < 1e-6


def test_deep_tail_elements_do_not_change_the_others():
    """Newton runs (lax.cond) only when some element is in the deep tail; the rest are equal."""
    lower = jnp.array([-1.0, 0.5, -INF, 1.5, -0.2])
    upper = jnp.array([1.0, 2.0, -1.0, INF, 40.0])
    key = jax.random.key(7)
    u = jax.random.uniform(key, (5,), minval=1e-7, maxval=1.0)
    from guided_jax.decode.truncated import truncated_from_uniform

    near = jax.jit(truncated_from_uniform)(u, lower, upper)
    with_tail = jax.jit(truncated_from_uniform)(jnp.append(u, 0.3), jnp.append(lower, 40.0), jnp.append(upper, 41.0))
    np.testing.assert_array_equal(near, with_tail[:5])
    assert 40.0 <= float(with_tail[5]) <= 41.0


def test_vmapped_quantile_equals_single_calls_with_and_without_deep_tail_rows():
    """Under vmap the deep-tail cond covers the whole batch (a custom batching rule): rows in
    and out of the deep tail each equal their unbatched call, nested vmaps included."""
    from guided_jax.decode.truncated import _quantile

    rows = jnp.array([[-0.5, -3.0, -10.0], [-0.1, -40.0, -2.0], [-29.0, -1.0, -500.0], [-0.7, -0.2, -5.0]])
    single = jnp.stack([jax.jit(_quantile)(row) for row in rows])
    np.testing.assert_array_equal(jax.jit(jax.vmap(_quantile))(rows), single)
    np.testing.assert_array_equal(jax.jit(jax.vmap(jax.vmap(_quantile)))(rows[:, None]), single[:, None])
    pick = jnp.array([0, 3])  # no row in the deep tail: Newton skipped
    np.testing.assert_array_equal(jax.vmap(_quantile)(rows[pick]), single[pick])


def test_sampling_stays_differentiable_also_under_vmap():
    """The quantile's custom batching rule keeps its gradient (Phi / phi), checked against
    central differences above and in the deep tail, and batched gradients equal single ones."""
    from guided_jax.decode.truncated import _quantile, truncated_from_uniform

    log_p = jnp.array([-0.2, -1.0, -5.0, -29.0, -45.0, -300.0])
    grad = jax.vmap(jax.grad(_quantile))(log_p)
    h = 1e-2 * jnp.maximum(1.0, jnp.abs(log_p))
    numeric = (jax.vmap(_quantile)(log_p + h) - jax.vmap(_quantile)(log_p - h)) / (2 * h)
    np.testing.assert_allclose(grad, numeric, rtol=2e-3)
    np.testing.assert_array_equal(jax.grad(lambda x: _quantile(x).sum())(log_p), grad)

    def sample(mean):  # one reparameterised draw in [mean - 1, mean + 1]
        return truncated_from_uniform(jnp.float32(0.3), mean - 1.0, mean + 1.0)

    means = jnp.array([0.2, -3.0, 2.5])
    np.testing.assert_allclose(jax.vmap(jax.grad(sample))(means), [jax.grad(sample)(m) for m in means], rtol=1e-6)


def test_open_intervals_draw_ndtri_directly_and_agree_with_the_log_space_path():
    """Where every interval is open the quantile is ndtri(u) itself (the compiled CPU call's
    where it is on: jax's to float32 rounding); one bounded interval in the array sends all of
    it through the log-space path, which agrees to float32 rounding."""
    from jax.scipy.special import ndtri

    from guided_jax.decode.truncated import _log_p, _ndtri, _quantile, truncated_from_uniform

    u = jnp.asarray(np.concatenate([np.geomspace(1e-7, 0.5, 200), 1.0 - np.geomspace(0.5, 6e-8, 200)]), jnp.float32)
    open_ = jax.jit(truncated_from_uniform)(u, jnp.full_like(u, -INF), jnp.full_like(u, INF))
    np.testing.assert_array_equal(open_, jax.jit(_ndtri)(u))
    np.testing.assert_allclose(open_, jax.jit(ndtri)(u), rtol=2e-6, atol=2e-6)
    log_space = jax.jit(lambda u: _quantile(_log_p(u, -INF, 0.0)))(u)
    np.testing.assert_allclose(open_, log_space, rtol=2e-6, atol=2e-6)
    lower, upper = jnp.full_like(u, -INF).at[0].set(-10.0), jnp.full_like(u, INF)  # one bound far in a tail
    mixed = jax.jit(truncated_from_uniform)(u, lower, upper)
    np.testing.assert_array_equal(mixed[1:], log_space[1:])
    assert float(mixed[0]) >= -10.0  # that interval is mirrored onto [-inf, 10]: -ndtri(u), to rounding
    np.testing.assert_allclose(-mixed[0], open_[0], rtol=2e-6)


def test_vmapped_open_interval_shortcut_equals_single_calls():
    """The shortcut's cond covers the whole batch (a custom batching rule, arguments of any rank
    and batching aligned): each row equals its single call, exactly where all rows take the same
    path, to rounding where open and bounded rows share a batch; gradients pass through it."""
    from guided_jax.decode.truncated import truncated_from_uniform, truncated_normal

    u = jax.random.uniform(jax.random.key(3), (4, 2, 3), minval=1e-7, maxval=1.0)
    lower = jnp.full((4, 1, 3), -INF).at[2, 0, 1].set(0.5)  # row 2 bounded, the others open
    upper = jnp.full((3,), INF)
    one = jax.jit(truncated_from_uniform)
    single = jnp.stack([one(u[i], lower[i], upper) for i in range(4)])
    batched_rows = jax.jit(jax.vmap(truncated_from_uniform, in_axes=(0, 0, None)))
    batched = batched_rows(u, lower, upper)
    np.testing.assert_allclose(batched, single, rtol=2e-6, atol=2e-6)
    open_rows = jnp.array([0, 1, 3])
    np.testing.assert_array_equal(batched_rows(u[open_rows], lower[open_rows], upper), single[open_rows])
    shared = jnp.stack([one(u[i], lower[2], upper) for i in range(4)])  # unbatched bounds
    shared_bounds = jax.jit(jax.vmap(truncated_from_uniform, in_axes=(0, None, None)))
    np.testing.assert_array_equal(shared_bounds(u, lower[2], upper), shared)
    assert float(batched[2, 0, 1]) >= 0.5 and float(batched[2, 1, 1]) >= 0.5

    def sample(mean):  # one reparameterised draw without bounds: d sample / d mean = 1
        return truncated_normal(jax.random.key(1), mean, jnp.ones(2), jnp.full(2, -INF), jnp.full(2, INF)).sum()

    np.testing.assert_allclose(jax.jit(jax.vmap(jax.grad(sample)))(jnp.zeros((3, 2))), np.ones((3, 2)), rtol=1e-6)


@pytest.mark.parametrize("lower, upper", [(-INF, INF), (-INF, 0.7), (-0.4, INF), (-0.4, 0.7)])
def test_gradients_through_absent_bounds_are_finite_and_right(lower, upper):
    """An absent (infinite) bound has a zero gradient, not NaN (autodiff of log_ndtr(-inf) is
    inf): sampling and the truncated mean, against central differences."""
    from guided_jax.decode.truncated import truncated_from_uniform

    def draw(mean):  # one reparameterised draw from N(mean, 1) truncated to [lower, upper]
        return mean + truncated_from_uniform(jnp.float32(0.3), lower - mean, upper - mean)

    def mean_of(mean):
        return truncated_normal_mean(mean, jnp.float32(1.0), jnp.float32(lower), jnp.float32(upper))

    for f in (draw, mean_of):
        at, h = jnp.float32(0.1), 1e-2
        grad = float(jax.grad(f)(at))
        assert np.isfinite(grad)
        np.testing.assert_allclose(grad, (float(f(at + h)) - float(f(at - h))) / (2 * h), rtol=2e-3, atol=1e-4)


@pytest.mark.parametrize("shape", [(3,), (25, 25, 3), (7, 1, 5)])
def test_unrolled_threefry_draws_what_jax_random_draws(shape):
    """Bit for bit under jit: typed and legacy keys, one key and vmapped keys."""

    def both(key):
        return threefry.uniform(key, shape, 1e-7, 1.0), jax.random.uniform(key, shape, minval=1e-7, maxval=1.0)

    for key in (jax.random.key(11), jax.random.PRNGKey(12)):
        ours, theirs = jax.jit(both)(key)
        np.testing.assert_array_equal(ours, theirs)
        ours, theirs = jax.jit(jax.vmap(both))(jax.random.split(key, 62))
        np.testing.assert_array_equal(ours, theirs)
    counts = jnp.arange(4, dtype=jnp.uint32), jnp.arange(4, dtype=jnp.uint32) * 7
    hashed = threefry.threefry2x32(np.uint32(5), np.uint32(9), *counts)
    reference = jax.extend.random.threefry_2x32(jnp.array([5, 9], jnp.uint32), jnp.concatenate(counts))
    np.testing.assert_array_equal(jnp.concatenate(hashed), reference)


@pytest.mark.parametrize("num, shape", [(1, (7,)), (2, (32, 4)), (62, (1, 16))])
def test_unrolled_split_and_normal_are_jax_randoms(num, shape):
    """``threefry.split`` and ``threefry.normal`` equal ``jax.random.split`` / ``normal`` bit for
    bit under jit and vmap, for typed and legacy keys (whose split stays legacy key data)."""

    def both(key):
        return (threefry.split(key, num), jax.random.split(key, num), threefry.normal(key, shape),
                jax.random.normal(key, shape))  # fmt: skip

    data = lambda k: jax.random.key_data(k) if jax.dtypes.issubdtype(k.dtype, jax.dtypes.prng_key) else k  # noqa: E731
    for key in (jax.random.key(11), jax.random.PRNGKey(12), jax.random.key(2**31 + 5)):
        for run, keys in ((jax.jit(both), key), (jax.jit(jax.vmap(both)), jax.random.split(key, 3))):
            ours_split, split, ours_normal, normal = run(keys)
            assert ours_split.dtype == split.dtype and ours_split.shape == split.shape
            np.testing.assert_array_equal(data(ours_split), data(split))
            np.testing.assert_array_equal(ours_normal, normal)
    with jax.threefry_partitionable(False):  # the other stream: jax.random's own
        key = jax.random.key(4)
        np.testing.assert_array_equal(data(threefry.split(key, 3)), data(jax.random.split(key, 3)))
        np.testing.assert_array_equal(threefry.normal(key, (5,)), jax.random.normal(key, (5,)))


def test_other_key_implementations_and_streams_fall_back_to_jax_random():
    key = jax.random.key(3, impl="rbg")
    reference = jax.random.uniform(key, (4, 3), minval=1e-7, maxval=1.0)
    np.testing.assert_array_equal(threefry.uniform(key, (4, 3), 1e-7, 1.0), reference)
    key = jax.random.key(4)
    with jax.threefry_partitionable(False):  # the other threefry stream: jax.random's own draws
        ours = jax.jit(lambda k: threefry.uniform(k, (5, 3), 1e-7, 1.0))(key)
        np.testing.assert_array_equal(ours, jax.jit(lambda k: jax.random.uniform(k, (5, 3), minval=1e-7))(key))
    assert not np.array_equal(ours, threefry.uniform(key, (5, 3), 1e-7, 1.0))
