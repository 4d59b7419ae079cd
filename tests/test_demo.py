"""guided-jax demo end to end with a tiny model, the constraint placement, the missing-model error."""

import json

import numpy as np
import pytest
from helpers import untrained_ee_model

import guided_jax.pretrained as pretrained
from guided_jax.cli import main
from guided_jax.demo import obstacles_on, pick_demonstration, position_box, run_demo, summary_table, via_point


def test_demo_runs_end_to_end_and_writes_its_files(tmp_path):
    model, data = untrained_ee_model(16, 64, seed=0)
    # beam width 1 shares the other scenarios' compilation (beam search itself: tests/test_generate.py)
    results = run_demo(tmp_path, model=model, repeats=0, data=data.subset(slice(0, 4)), beam_size=1, verbose=False)
    for name in ("paths_3d.png", "axes.png", "tracking.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = json.loads((tmp_path / "results.json").read_text())
    rows = {row["scenario"]: row for row in saved["scenarios"]}
    assert len(rows) == 6 and len(saved["paths"]) == 6
    # hard constraints hold whatever the model: the truncated position bound and the bridge's via point
    assert rows["position cuboid"]["satisfied"] and rows["via point (bridge)"]["satisfied"]
    assert rows["via point (bridge)"]["unguided_violation"]["via"] > 0.05  # 10 cm off the posterior path
    assert rows["position cuboid"]["constraint_values"]["position"][0][0] is not None
    ex = saved["execution"]
    assert isinstance(ex["stable"], bool) and np.isfinite(ex["bare_pd_max_error_m"])
    if ex["stable"]:  # an untrained model's path may make the IK jump branches: reported, not hidden
        assert ex["rms_error_m"] <= ex["max_error_m"]
    else:
        assert ex["max_error_m"] is None  # NaN written as null: results.json stays strict JSON
    assert len(ex["measured_ee"]) == 64 and results["seconds"] > 0
    table = summary_table(saved)
    assert all(name in table for name in rows) and "tracking error" in table


def test_summary_names_an_ik_miss():
    """An execution whose IK could not follow the path says so, with the size of the miss."""
    execution = dict(scenario="obstacles, beam 25", max_error_m=0.9, rms_error_m=0.4, max_ik_error_m=1.127,
                     ik_restarts=0, stable=True, min_obstacle_clearance_m=0.1, bare_pd_max_error_m=1.1,
                     bare_pd_rms_error_m=0.6, peak_joint_speed_rad_s=[1.0], joint_speed_limits_rad_s=[2.0])  # fmt: skip
    missed = summary_table({"scenarios": [], "execution": execution})
    assert "the IK missed the path by up to 1127 mm" in missed
    followed = summary_table({"scenarios": [], "execution": {**execution, "max_ik_error_m": 1e-5}})
    assert "missed" not in followed and "peak joint speed: 0.50 x" in followed


def test_constraints_are_placed_against_the_unguided_path():
    t = np.linspace(0, 1, 64)[:, None]
    path = np.hstack([t, 0.3 * np.sin(np.pi * t), 0.2 * t])  # bulges 0.3 m in y beyond start and goal
    lo, hi = position_box(path)
    assert (path[[0, -1]] >= lo).all() and (path[[0, -1]] <= hi).all()  # start and goal inside
    assert path[:, 1].max() - hi[1] == pytest.approx(0.5 * (0.3 - 0.01), abs=1e-3)  # half the overshoot cut
    via = via_point(path, 32)
    assert np.linalg.norm(via - path[32]) == pytest.approx(0.1)
    assert abs(np.dot(via - path[32], path[33] - path[31])) < 1e-9  # perpendicular to the path
    centers, radii = obstacles_on(path)
    assert np.min(np.linalg.norm(centers[:, None] - path[None], axis=-1), axis=1).max() == 0.0  # on the path
    assert (np.linalg.norm(centers[:, None] - path[None, [0, -1]], axis=-1) > radii[:, None]).all()


def test_demonstration_is_the_longest_direct_move():
    t = np.linspace(0, 1, 8)[:, None]
    straight = np.hstack([t, 0 * t, 0 * t])
    detour = np.hstack([t * 1.2, np.sin(np.pi * t), 0 * t])  # longer move, but a sweep
    assert pick_demonstration(np.stack([detour, 0.5 * straight, straight])) == 2


def test_missing_pretrained_model_gives_a_clear_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    with pytest.raises(pretrained.UnknownPretrainedError, match="'panda-ee' is not shipped.*--model"):
        run_demo(tmp_path / "out")
    assert main(["demo", "--out", str(tmp_path / "out")]) == 2
    assert "not shipped" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
