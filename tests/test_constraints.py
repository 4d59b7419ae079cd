"""Constraint items and their combination into one fixed-shape Constraints value."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import guided_jax as gj
from guided_jax.decode.constraints import (
    DEFAULT_OBSTACLE_WEIGHT,
    SEARCH_MARGIN,
    Box,
    Constraints,
    ViaPoints,
    as_constraints,
)

INF = np.inf


def test_bounds_of_one_kind_intersect_per_dimension():
    cons = Constraints.combine(
        3,
        [
            gj.PositionBounds([-1.0, -2.0, -INF], [1.0, 2.0, 3.0]),
            gj.PositionBounds(-0.5, None),
            gj.VelocityBounds(-2.0, 2.0, dt=0.1),  # per second: ±0.2 per step
            gj.VelocityBounds([-0.1, -1.0, -1.0], 1.0),
            gj.AccelerationBounds(-10.0, 5.0, dt=0.1),  # per s²: [-0.1, 0.05] per step²
        ],
    )
    np.testing.assert_allclose(cons.position.lower, [-0.5, -0.5, -0.5])
    np.testing.assert_allclose(cons.position.upper, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(cons.velocity.lower, [-0.1, -0.2, -0.2], rtol=1e-6)
    np.testing.assert_allclose(cons.velocity.upper, [0.2, 0.2, 0.2], rtol=1e-6)
    np.testing.assert_allclose(cons.acceleration.lower, [-0.1] * 3, rtol=1e-6)
    np.testing.assert_allclose(cons.acceleration.upper, [0.05] * 3, rtol=1e-6)
    assert np.isinf(np.asarray(Constraints.combine(3, []).position.upper)).all()


def test_combine_equals_create():
    via = np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], np.float32)
    created = Constraints.create(
        3, position=(-1.0, 1.0), velocity=(-0.5, 0.5), acceleration=(-2.0, 2.0), dt=0.1, via_times=[3, 9],
        via_positions=via, via_sigma=[0.01, 0.02], max_via=4, obstacle_centers=[[0, 0, 0.5], [0.2, 0, 0.5]],
        obstacle_radii=0.1, obstacle_weight=50.0, max_obstacles=3,
    )  # fmt: skip
    combined = Constraints.combine(
        3,
        [
            gj.ViaPoint(9, via[1], sigma=0.02),
            gj.PositionBounds(-1.0, 1.0),
            gj.SphereObstacles([[0, 0, 0.5], [0.2, 0, 0.5]], 0.1, weight=50.0),
            gj.VelocityBounds(-0.5, 0.5, dt=0.1),
            gj.AccelerationBounds(-2.0, 2.0, dt=0.1),
            gj.ViaPoint(3, via[0], sigma=0.01),
        ],
        max_via=4,
        max_obstacles=3,
    )
    # the same via points, in the order given (padding inactive)
    order = np.array([1, 0, 2, 3])
    np.testing.assert_array_equal(np.asarray(created.via.time)[order[:2]], np.asarray(combined.via.time)[:2])
    np.testing.assert_allclose(np.asarray(created.via.position)[order], np.asarray(combined.via.position))
    np.testing.assert_allclose(np.asarray(created.via.sigma)[order], np.asarray(combined.via.sigma))
    np.testing.assert_array_equal(created.via.active, combined.via.active)
    assert eqx.tree_equal(created.position, combined.position)
    assert eqx.tree_equal(created.velocity, combined.velocity)
    assert eqx.tree_equal(created.acceleration, combined.acceleration)
    assert eqx.tree_equal(created.obstacles, combined.obstacles)


def test_via_points_and_spheres_accumulate_padded_and_masked():
    items = [gj.ViaPoint(2, [0.0, 0.0]), gj.ViaPoint(5, [1.0, 1.0], sigma=0.05)]
    items += [
        gj.SphereObstacles([0.0, 0.0, 0.0], 0.1, weight=1.0),
        gj.SphereObstacles([[1, 0, 0], [2, 0, 0]], [0.2, 0.3]),
    ]
    cons = Constraints.combine(2, items, max_via=3, max_obstacles=4)
    assert cons.via.time.shape == (3,) and cons.via.position.shape == (3, 2)
    np.testing.assert_array_equal(cons.via.active, [True, True, False])
    np.testing.assert_array_equal(cons.via.time[:2], [2, 5])
    np.testing.assert_allclose(cons.via.sigma[:2], [0.01, 0.05])
    np.testing.assert_array_equal(cons.obstacles.active, [True, True, True, False])
    np.testing.assert_allclose(cons.obstacles.radius[:3], [0.1, 0.2, 0.3])
    w = DEFAULT_OBSTACLE_WEIGHT
    np.testing.assert_allclose(cons.obstacles.weight, [1.0, w, w, 0.0])  # each keeps its weight (else the default)
    # the penalty: gamma_o * max(r_o² - |p - c_o|², 0) summed over spheres, r_o the radius grown
    # by SEARCH_MARGIN (the search keeps that much clear); 0 outside every grown sphere
    r = np.array([0.1, 0.2, 0.3]) * (1 + SEARCH_MARGIN)
    assert float(cons.obstacles.penalty(jnp.array([0.5, 0.0, 0.0]))) == 0.0
    assert float(cons.obstacles.penalty(jnp.array([0.0, 0.1 * (1 + SEARCH_MARGIN) + 1e-3, 0.0]))) == 0.0
    assert float(cons.obstacles.penalty(jnp.array([0.0, 0.1 + 1e-3, 0.0]))) > 0.0  # in the margin
    np.testing.assert_allclose(cons.obstacles.penalty(jnp.array([0.05, 0.0, 0.0])), r[0] ** 2 - 0.0025, rtol=1e-5)
    np.testing.assert_allclose(cons.obstacles.penalty(jnp.array([2.0, 0.0, 0.0])), w * r[2] ** 2, rtol=1e-5)
    # a step from (-0.5, 0.05, 0) to (0.5, 0.05, 0) passes 0.05 from the first sphere's centre: both ends
    # are outside every sphere, the swept step is not
    ends = jnp.array([-0.5, 0.05, 0.0]), jnp.array([0.5, 0.05, 0.0])
    assert float(cons.obstacles.penalty(ends[1])) == 0.0 and float(cons.obstacles.penalty(ends[0])) == 0.0
    np.testing.assert_allclose(cons.obstacles.penalty(ends[1], previous=ends[0]), r[0] ** 2 - 0.0025, rtol=1e-5)

    # the coordinate-major form beam search scores with: the same penalties for (3, *N) points
    points = jax.random.uniform(jax.random.key(0), (2, 6, 5, 3), minval=-0.4, maxval=2.2)
    major = cons.obstacles.penalty_major(jnp.moveaxis(points[1], -1, 0), jnp.moveaxis(points[0], -1, 0))
    np.testing.assert_allclose(major, cons.obstacles.penalty(points[1], previous=points[0]), rtol=1e-6, atol=1e-9)
    assert (major > 0).sum() >= 2 and (major == 0).sum() >= 2  # the draw has steps inside and outside


def test_values_of_one_shape_stack_for_vmap():
    def make(v, t):
        return Constraints.combine(3, [gj.VelocityBounds(-v, v), gj.ViaPoint(t, [v, 0, 0])], max_via=2, max_obstacles=1)

    values = [make(0.1, 3), make(0.2, 4), make(0.3, 5)]
    assert len({jax.tree.structure(c) for c in values}) == 1
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *values)
    upper = jax.vmap(lambda c: c.velocity.upper[0])(stacked)
    np.testing.assert_allclose(upper, [0.1, 0.2, 0.3], rtol=1e-6)


def test_a_single_item_or_none_is_accepted():
    assert eqx.tree_equal(as_constraints(None, 3), Constraints.combine(3, []))
    one = as_constraints(gj.PositionBounds(0.0, 1.0), 3)
    np.testing.assert_allclose(one.position.upper, [1.0, 1.0, 1.0])


BAD_ITEMS = [
    (lambda: gj.PositionBounds([0.0, 1.0], [1.0, 0.5]), r"PositionBounds: lower > upper in dimensions \[1\]"),
    (lambda: gj.PositionBounds(np.nan, 1.0), "PositionBounds.lower contains NaN"),
    (lambda: gj.PositionBounds(INF, INF), "lower may not be \\+inf"),
    (lambda: gj.PositionBounds("low", 1.0), "PositionBounds.lower must be a number"),
    (lambda: gj.VelocityBounds(0.1, -0.1), "VelocityBounds: lower > upper"),
    (lambda: gj.VelocityBounds(-1.0, 1.0, dt=0.0), "VelocityBounds.dt must be positive"),
    (lambda: gj.VelocityBounds(-1.0, 1.0, dt=np.inf), "VelocityBounds.dt must be finite"),
    (lambda: gj.AccelerationBounds(-1.0, 1.0, dt=-0.01), "AccelerationBounds.dt must be positive"),
    (lambda: gj.ViaPoint(0, [0, 0, 0]), r"ViaPoint.time must be >= 1"),
    (lambda: gj.ViaPoint(3.0, [0, 0, 0]), "ViaPoint.time must be one integer sample index"),
    (lambda: gj.ViaPoint(3, [0, np.nan, 0]), "ViaPoint.position must be finite"),
    (lambda: gj.ViaPoint(3, [0, np.inf, 0]), "ViaPoint.position must be finite"),
    (lambda: gj.ViaPoint(3, [0, 0, 0], sigma=0.0), "ViaPoint.sigma must be positive"),
    (lambda: gj.ViaPoint(3, [0, 0, 0], sigma=-1.0), "ViaPoint.sigma must be positive"),
    (lambda: gj.ViaPoint(3, [0, 0, 0], method="spline"), "ViaPoint.method must be one of bridge, gaussian"),
    (lambda: gj.SphereObstacles([0, 0, 0], 0.0), "SphereObstacles.radii must be positive"),
    (lambda: gj.SphereObstacles([[0, 0, 0], [1, 1, 1]], [0.1, -0.1]), "SphereObstacles.radii must be positive"),
    (lambda: gj.SphereObstacles([0, 0], 0.1), r"SphereObstacles.centers must have shape \(O, 3\)"),
    (lambda: gj.SphereObstacles([[0, 0, 0]], [0.1, 0.2]), "SphereObstacles.radii has shape"),
    (lambda: gj.SphereObstacles([0, np.nan, 0], 0.1), "SphereObstacles.centers must be finite"),
    (lambda: gj.SphereObstacles([0, 0, 0], 0.1, weight=-1.0), "SphereObstacles.weight must be non-negative"),
]


@pytest.mark.parametrize("make,match", BAD_ITEMS)
def test_bad_items_are_refused(make, match):
    with pytest.raises(ValueError, match=match):
        make()


BAD_COMBINATIONS = [
    ([gj.PositionBounds([0.0, 0.0], 1.0)], r"constraints\[0\] \(PositionBounds\).lower has shape \(2,\); allowed"),
    ([gj.ViaPoint(3, [0.0, 0.0])], r"constraints\[0\] \(ViaPoint\).position has shape \(2,\); allowed: \(3,\)"),
    ([gj.PositionBounds(0.0, 1.0), gj.PositionBounds(2.0, 3.0)], "PositionBounds items have an empty intersection"),
    ([gj.ViaPoint(3, [0, 0, 0]), gj.ViaPoint(4, [0, 0, 0], method="gaussian")], "share one method"),
    ([gj.ViaPoint(3, [0, 0, 0]), gj.ViaPoint(3, [1, 0, 0])], "via point times must be distinct"),
    ([(0.0, 1.0)], r"constraints\[0\] is a tuple; allowed: PositionBounds, VelocityBounds"),
]


@pytest.mark.parametrize("items,match", BAD_COMBINATIONS)
def test_bad_combinations_are_refused(items, match):
    with pytest.raises(ValueError, match=match):
        Constraints.combine(3, items)


def test_bad_sizes_and_horizons_are_refused():
    vias = [gj.ViaPoint(t, [0, 0, 0]) for t in (2, 3, 4)]
    with pytest.raises(ValueError, match="3 items exceed max_via=2"):
        Constraints.combine(3, vias, max_via=2)
    with pytest.raises(ValueError, match="max_obstacles must be a positive integer"):
        Constraints.combine(3, [], max_obstacles=0)
    with pytest.raises(ValueError, match=r"lie outside 1 \.\. 14 \(horizon 16\)"):
        as_constraints(vias + [gj.ViaPoint(15, [0, 0, 0])], 3, horizon=16)
    with pytest.raises(ValueError, match="the model has 3"):
        as_constraints(Constraints.combine(2, []), 3)
    with pytest.raises(ValueError, match="constraints must be None, a Constraints value, or a list"):
        as_constraints({"velocity": (-1, 1)}, 3)
    with pytest.raises(ValueError, match="lower > upper"):
        Constraints.create(3, velocity=(0.1, -0.1))
    with pytest.raises(ValueError, match="dt must be positive"):
        Constraints.create(3, velocity=(-0.1, 0.1), dt=0.0)
    with pytest.raises(ValueError, match="via_method must be one of"):
        Constraints.create(3, via_times=[2], via_positions=[[0, 0, 0]], via_method="cubic")


def test_hand_built_values_are_checked_too():
    via = Constraints.combine(3, [gj.ViaPoint(2, [0, 0, 0])]).via
    with pytest.raises(ValueError, match="via point sigma must be positive"):
        ViaPoints(via.time, via.position, jnp.zeros(1), via.active)
    with pytest.raises(ValueError, match="via method must be one of"):
        ViaPoints(via.time, via.position, via.sigma, via.active, method="spline")
    with pytest.raises(ValueError, match="Box.lower contains NaN"):
        Box(jnp.array([0.0, jnp.nan, 0.0]), jnp.ones(3))
    with pytest.raises(ValueError, match="velocity bounds have shape"):
        good = Constraints.combine(3, [])
        Constraints(good.position, Box(jnp.zeros(2), jnp.ones(2)), good.acceleration, good.via, good.obstacles)
