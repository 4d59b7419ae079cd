"""Demonstration data: episode definition, both backends, Dataset file, resumption, errors."""

import dataclasses
import json
import zipfile

import numpy as np
import pytest

import guided_jax as gj
from guided_jax.cli import main
from guided_jax.data.backend_mujoco import MujocoSimulator
from guided_jax.data.episodes import EpisodeConfig, sample_episodes, simulation_model

SHORT = EpisodeConfig(horizon=12, via_probability=0.5, via_steps=(2, 6))


@pytest.fixture(scope="module")
def panda():
    return gj.load_robot("panda")


def test_episode_parameters_depend_only_on_seed_and_index(panda):
    cfg = EpisodeConfig()
    a = sample_episodes(panda, cfg, 7, np.arange(10))
    b = sample_episodes(panda, cfg, 7, np.arange(5, 10))
    np.testing.assert_array_equal(a.start[5:], b.start)
    np.testing.assert_array_equal(a.via_steps[5:], b.via_steps)
    c = sample_episodes(panda, cfg, 8, np.arange(10))
    assert not np.allclose(a.start, c.start)
    low, high = panda.joint_range.T
    inner = cfg.margin * (high - low)
    for q in (a.start, a.goal, a.via):
        assert ((q >= low + inner) & (q <= high - inner)).all()


def test_mjx_equals_mujoco_c_within_float32_tolerance(panda):
    from guided_jax.data.backend_mjx import MjxSimulator

    params = sample_episodes(panda, SHORT, 2, np.arange(3))
    assert params.via_steps.any() and not params.via_steps.all()  # both kinds of episode
    model = simulation_model(panda, SHORT)
    with MujocoSimulator(model, SHORT, threads=2) as c_sim:
        q_c, v_c = c_sim.simulate(params)
    simulator = MjxSimulator(model, SHORT)
    q_mjx, v_mjx = simulator.simulate(params)
    assert np.abs(q_c[:, -1] - q_c[:, 0]).max() > 0.1  # the arm really moved
    np.testing.assert_allclose(q_mjx, q_c, atol=2e-5)
    np.testing.assert_allclose(v_mjx, v_c, rtol=1e-4, atol=1e-4)
    # a second simulator of the same model shares the compiled program; another model does not
    again = MjxSimulator(simulation_model(panda, SHORT), SHORT)
    assert again._run is simulator._run
    np.testing.assert_array_equal(again.simulate(params)[0], q_mjx)
    heavier = simulation_model(panda, SHORT)
    heavier.body_mass[1] += 0.5
    assert MjxSimulator(heavier, SHORT)._run is not simulator._run
    assert MjxSimulator(model, dataclasses.replace(SHORT, substeps=SHORT.substeps + 1))._run is not simulator._run


def test_dataset_shapes_padding_and_end_effector(panda):
    data = gj.generate_dataset("ur5e", 6, seed=1, backend="mujoco", config=SHORT)
    assert data.joints.shape == (6, 12, 7) and data.ee.shape == (6, 12, 3)
    assert data.joints.dtype == np.float32 and data.ee.dtype == np.float32
    assert (data.joints[..., 6] == 0).all()  # UR5e has 6 joints; the 7th is padding
    ur5e = gj.load_robot("ur5e")
    import jax

    np.testing.assert_allclose(jax.vmap(ur5e.fk)(data.joints[0, :, :6]), data.ee[0], atol=1e-6)
    meta = data.metadata
    assert meta["seed"] == 1 and meta["dt"] == pytest.approx(0.05) and len(meta["kp"]) == 6
    assert meta["package_version"] == gj.__version__


def test_unstable_episodes_are_dropped_counted_and_replaced(panda):
    strict = dataclasses.replace(SHORT, max_speed=5.5)  # fast moves count as unstable here
    data = gj.generate_dataset(panda, 16, seed=0, backend="mujoco", config=strict, chunk_size=8)
    dropped = data.metadata["dropped"]
    assert len(data) == 16 and dropped > 0
    # Reference: simulate the first draws directly; the kept ones are the slow ones, in order.
    params = sample_episodes(panda, strict, 0, np.arange(16 + dropped))
    with MujocoSimulator(simulation_model(panda, strict), strict) as sim:
        qpos, qvel_max = sim.simulate(params)
    assert (qvel_max <= 5.5).sum() == 16 and qvel_max[-1] <= 5.5
    np.testing.assert_allclose(data.joints[..., :7], qpos[qvel_max <= 5.5], atol=1e-6)


def test_save_load_round_trip_and_checksum(tmp_path, panda):
    data = gj.generate_dataset(panda, 4, seed=0, backend="mujoco", config=SHORT)
    path = data.save(tmp_path / "d.npz")
    back = gj.Dataset.load(path)
    np.testing.assert_array_equal(back.joints, data.joints)
    np.testing.assert_array_equal(back.ee, data.ee)
    assert back.robot == "panda" and back.metadata == data.metadata
    # Alter one number inside the file: the checksum catches it.
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    raw = bytearray(members["joints.npy"])
    raw[-1] ^= 0x01
    members["joints.npy"] = bytes(raw)
    with zipfile.ZipFile(tmp_path / "bad.npz", "w") as archive:
        for name, payload in members.items():
            archive.writestr(name, payload)
    with pytest.raises(gj.DatasetFormatError, match="checksum"):
        gj.Dataset.load(tmp_path / "bad.npz")
    (tmp_path / "cut.npz").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(gj.DatasetFormatError, match="corrupt or truncated"):
        gj.Dataset.load(tmp_path / "cut.npz")


def test_split_is_deterministic_and_disjoint(panda):
    data = gj.generate_dataset(panda, 20, seed=0, backend="mujoco", config=SHORT)
    train, val, test = data.split(train=None, val=4, test=3)
    assert (len(train), len(val), len(test)) == (13, 4, 3)
    joined = np.concatenate([val.joints, test.joints, train.joints])
    np.testing.assert_array_equal(joined, data.joints)
    with pytest.raises(ValueError, match="cannot split 20 episodes"):
        data.split()  # the default 20,000 / 2,048 / 2,048 needs 24,096 episodes


def test_a_longer_dataset_extends_a_shorter_one(panda):
    """The recipes train on more episodes (``episodes=135_168``) with the validation and test
    splits of the 24,576: a longer dataset of the same seed starts with the shorter one, even with
    unstable episodes dropped and other chunk sizes."""
    strict = dataclasses.replace(SHORT, max_speed=5.5)  # fast moves count as unstable here
    short = gj.generate_dataset(panda, 10, seed=0, backend="mujoco", config=strict, chunk_size=4)
    long = gj.generate_dataset(panda, 18, seed=0, backend="mujoco", config=strict, chunk_size=8)
    assert short.metadata["dropped"] > 0
    np.testing.assert_array_equal(long.joints[:10], short.joints)
    for a, b in zip(short.split(train=None, val=3, test=3)[1:], long.split(train=None, val=3, test=3)[1:], strict=True):
        np.testing.assert_array_equal(a.joints, b.joints)


def test_interrupted_run_resumes_to_the_same_file(tmp_path, panda):
    whole = tmp_path / "whole.npz"
    gj.generate_dataset(panda, 20, seed=5, backend="mujoco", config=SHORT, out=whole, chunk_size=6)

    def interrupt_after_second_chunk(index):
        if index == 1:
            raise KeyboardInterrupt

    resumed = tmp_path / "resumed.npz"
    with pytest.raises(KeyboardInterrupt):
        gj.generate_dataset(
            panda, 20, seed=5, backend="mujoco", config=SHORT, out=resumed, chunk_size=6,
            on_chunk=interrupt_after_second_chunk,
        )  # fmt: skip
    assert not resumed.exists()
    partial = tmp_path / "resumed.npz.partial"
    assert sorted(p.name for p in partial.glob("chunk_*.npz")) == ["chunk_00000.npz", "chunk_00001.npz"]
    simulated = []
    gj.generate_dataset(
        panda, 20, seed=5, backend="mujoco", config=SHORT, out=resumed, chunk_size=6, on_chunk=simulated.append
    )
    assert resumed.read_bytes() == whole.read_bytes()
    assert not partial.exists()
    # Different arguments never mix with another run's chunks.
    with pytest.raises(KeyboardInterrupt):
        gj.generate_dataset(panda, 20, seed=5, backend="mujoco", config=SHORT, out=resumed, chunk_size=6,
                            on_chunk=interrupt_after_second_chunk)  # fmt: skip
    with pytest.raises(ValueError, match="other arguments"):
        gj.generate_dataset(panda, 20, seed=6, backend="mujoco", config=SHORT, out=resumed, chunk_size=6)


def test_bad_arguments_raise_clear_errors(tmp_path, panda):
    with pytest.raises(ValueError, match="episodes must be a positive integer"):
        gj.generate_dataset(panda, 0, backend="mujoco")
    with pytest.raises(ValueError, match="backend must be one of auto, mjx, mujoco"):
        gj.generate_dataset(panda, 4, backend="gpu")
    with pytest.raises(ValueError, match="horizon must be at least 2"):
        EpisodeConfig(horizon=1)
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(PermissionError, match="cannot create folder"):
        gj.generate_dataset(panda, 4, backend="mujoco", config=SHORT, out=blocker / "sub" / "d.npz")
    assert list(tmp_path.iterdir()) == [blocker]


def test_cli_datagen_writes_a_loadable_file(tmp_path, capsys):
    out = tmp_path / "data" / "iiwa.npz"
    code = main(["datagen", "--robot", "iiwa", "--episodes", "5", "--backend", "mujoco", "--out", str(out), "--quiet"])
    assert code == 0
    data = gj.Dataset.load(out)
    assert len(data) == 5 and data.robot == "iiwa"
    assert "wrote" in capsys.readouterr().out


def test_cli_reports_bad_input(tmp_path, capsys):
    assert main(["datagen", "--robot", "kuka", "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert "unknown robot 'kuka'" in err and "panda" in err
    with pytest.raises(SystemExit):
        main(["datagen", "--episodes", "-3", "--out", str(tmp_path / "x.npz")])
    assert "expected a positive integer" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


def test_metadata_is_json(panda):
    data = gj.generate_dataset(panda, 2, backend="mujoco", config=SHORT)
    assert json.loads(json.dumps(data.metadata)) == data.metadata
