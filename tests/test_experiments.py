"""Every experiment of paper §IV runs end to end on tiny untrained models (figures written, and
the guarantees that hold for any model: bounds and bridge via points are met exactly)."""

import json

import equinox as eqx
import jax
import pytest

import guided_jax as gj
import guided_jax.experiments.common as common
import guided_jax.pretrained as pretrained
from guided_jax.experiments import EXPERIMENTS, run_experiment
from guided_jax.model import Normalizer, init_model, tiny_config

MODELS = {"panda-ee": ("panda", "ee"), "iiwa-joint": ("iiwa", "joint"), "multi-ee": ("iiwa", "ee"),
          "iiwa-ee": ("iiwa", "ee"), "ur5e-ee": ("ur5e", "ee"), "sawyer-ee": ("sawyer", "ee")}  # fmt: skip


@pytest.fixture(scope="module")
def tiny_pretrained(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pretrained")
    data = {r: gj.generate_dataset(r, 8, seed=0, backend="mujoco") for r in ("panda", "iiwa", "ur5e", "sawyer")}
    for name, (robot, space) in MODELS.items():
        x = data[robot].ee if space == "ee" else data[robot].joints
        model = init_model(tiny_config(x.shape[-1]), space=space, robot=robot, key=jax.random.key(0))
        gj.save_model(folder / f"{name}.gjm", eqx.tree_at(lambda m: m.normalizer, model, Normalizer.fit(x)))
    return folder


@pytest.fixture
def tiny_setup(tiny_pretrained, tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tiny_pretrained)
    monkeypatch.setenv("GUIDED_JAX_DATA", str(tmp_path / "data"))
    monkeypatch.setattr(common, "VAL", 4)  # test episodes 4..7 of an 8-episode simulation
    monkeypatch.setattr(common, "TEST", 4)
    return tmp_path


def _run(name, out):
    results = run_experiment(name, out / name, problems=2)
    assert json.loads((out / name / "results.json").read_text())["experiment"] == name
    assert list((out / name).glob("*.png"))
    return results


@pytest.mark.slow
def test_distances_and_multi_robot(tiny_setup):
    for name in ("distances", "multi_robot"):
        results = _run(name, tiny_setup)
        assert "NaN" not in json.dumps(results)
    assert set(results["single"]) == {"iiwa-ee", "ur5e-ee", "sawyer-ee"}


def test_bounds_hold_exactly_in_the_bound_experiments(tiny_setup):
    va = _run("velocity_acceleration", tiny_setup)
    assert va["table_I"]["velocity bound"]["prior"] <= 0.050 + 1e-6
    assert va["table_I"]["acceleration bound"]["posterior"] <= 0.020 + 1e-6
    assert va["rows"]["prior, velocity bound"]["fraction_of_generated_steps_within"] == 1.0
    pb = _run("position_bound", tiny_setup)
    assert pb["posterior"]["fraction_of_steps_inside"] == 1.0 and pb["prior"]["fraction_of_steps_inside"] == 1.0


def test_via_points_bridge_and_cbs_reach_the_via_point(tiny_setup):
    vp = _run("via_points", tiny_setup)
    for method in ("bridge", "bridge + CBS (beam 5)", "ProMP"):
        assert vp[method]["via_error_m"]["max"] < 1e-4


@pytest.mark.slow
def test_obstacles_runs(tiny_setup):
    ob = _run("obstacles", tiny_setup)
    assert 0.0 <= ob["posterior"]["success_rate_segments"] <= 1.0
    assert ob["prior"]["unadapted_collides"] == 1.0  # spheres are centred on the unadapted path


def test_unknown_experiment_is_named():
    with pytest.raises(ValueError, match="experiment must be one of"):
        run_experiment("nope", "/tmp/x")
    assert len(EXPERIMENTS) == 6


def test_beam_search_clears_a_sphere_on_the_shipped_models_own_path(tmp_path, monkeypatch):
    """The shipped panda-ee is confident enough that the paper's beam search alone grazed the
    sphere in a third of these problems (experiments/RESULTS.md, Obstacles); the search aids
    (look-ahead, near-sphere exploration, margin) must keep every problem clear."""
    monkeypatch.setenv("GUIDED_JAX_DATA", str(tmp_path / "data"))
    results = run_experiment("obstacles", tmp_path / "obstacles", problems=16)
    for source in ("posterior", "prior"):
        assert results[source]["unadapted_collides"] == 1.0
        assert results[source]["success_rate_segments"] == 1.0, results[source]
        assert results[source]["goal_error_m"]["median"] < 0.01
