"""Scaling out: sharded MJX data generation and data-parallel training equal one device.

Several devices on a CPU need ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` set before
JAX starts, so those runs happen in subprocesses (this file run as a script, ``worker``
functions below); the rest of the suite keeps its one device. The multi-host test starts two
processes of two devices each, joined by ``jax.distributed.initialize`` over localhost (CPU
collectives through Gloo).

Tolerances. Data generation: an episode is simulated by the same program whichever device
runs it, but XLA compiles the program for the per-device batch, which changes float32 rounding
in the last bit (measured: at most 6e-8 rad; a 1-device mesh is bitwise equal); we allow
1e-6 rad and require the same episodes kept. Training: the batch mean and gradient sums are
reduced across devices in another order, so parameters after 4 steps differ by float32
rounding, amplified a little by the optimiser; we allow |a - b| <= 1e-6 + 1e-5 |b| (measured: at most 1.5e-8 apart).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve()
EPISODES, SEED = 12, 3
EPISODE_CONFIG = dict(horizon=4, substeps=2, via_steps=(1, 2))  # MJX on CPU is slow (SPEC §4): tiny episodes
TRAIN_ARGS = [
    "train", "--space", "joint", "--config", "tiny", "--steps", "4", "--eval-every", "4", "--batch-size", "8",
    "--train-size", "8", "--val-size", "2", "--test-size", "2", "--input-noise", "0.02", "--lr", "3e-3", "--quiet",
]  # fmt: skip  # joint space: mixup on, so samples are mixed across the shards of the batch
PARAM_ATOL, PARAM_RTOL = 1e-6, 1e-5  # measured: at most 1.5e-8 apart after the 4 steps
JOINT_ATOL = 1e-6


# --- workers: run in subprocesses with several host devices ------------------------------------


def worker_one_host(tmp: Path) -> None:
    """One process, 4 devices: datagen on 1 and on 4 devices, CLI training on 1 and on 4."""
    import jax

    import guided_jax as gj
    from guided_jax import distributed as dist
    from guided_jax.cli import main
    from guided_jax.model import Normalizer, init_model, named_config
    from guided_jax.train import TrainConfig
    from guided_jax.train.loop import make_train_step

    assert jax.device_count() == 4, jax.devices()
    config = gj.EpisodeConfig(**EPISODE_CONFIG)
    gj.generate_dataset("panda", EPISODES, seed=SEED, backend="mjx", config=config, out=tmp / "one.npz")
    # 5 episodes a chunk over 4 devices: each call padded to 8 episodes, the padding discarded
    gj.generate_dataset("panda", EPISODES, seed=SEED, backend="mjx", config=config, out=tmp / "four.npz",
                        chunk_size=5, devices=4)  # fmt: skip
    assert main([*TRAIN_ARGS, "--data", str(tmp / "one.npz"), "--out", str(tmp / "run_one")]) == 0
    assert main([*TRAIN_ARGS, "--data", str(tmp / "one.npz"), "--out", str(tmp / "run_four"), "--devices", "4"]) == 0
    errors = {}
    x = np.zeros((16, 4, 3), np.float32)
    model = init_model(named_config("tiny", 3), space="ee", robot="panda", normalizer=Normalizer.fit(x),
                       key=jax.random.key(0))  # fmt: skip
    try:
        make_train_step(TrainConfig(batch_size=6).resolved("ee"), x, model, dist.local_mesh(4))
    except ValueError as err:
        errors["batch"] = str(err)
    (tmp / "errors.json").write_text(json.dumps(errors))


def worker_multi_host(tmp: Path, data: Path) -> None:
    """One of 2 processes of 2 devices each (coordinator from the environment)."""
    from guided_jax.cli import main

    # --distributed: guided_jax.distributed.initialize() from JAX_COORDINATOR_ADDRESS etc.
    assert main([*TRAIN_ARGS, "--data", str(data), "--out", str(tmp / "run_multi"), "--devices", "all",
                 "--distributed"]) == 0  # fmt: skip
    import jax

    import guided_jax as gj

    assert (jax.process_count(), jax.device_count(), jax.local_device_count()) == (2, 4, 2)
    config = gj.EpisodeConfig(**EPISODE_CONFIG)
    kwargs = dict(seed=SEED, backend="mjx", config=config, out=tmp / "multi.npz", chunk_size=5, devices="all")

    def interrupt(index):
        if index == 1:
            raise InterruptedError

    try:  # interrupted after two chunks, then resumed: process 0 reads them and passes them on
        gj.generate_dataset("panda", EPISODES, **kwargs, on_chunk=interrupt)
    except InterruptedError:
        pass
    if jax.process_index() == 0:
        assert (tmp / "multi.npz.partial" / "chunk_00001.npz").exists() and not (tmp / "multi.npz").exists()
    data = gj.generate_dataset("panda", EPISODES, **kwargs)
    np.save(tmp / f"multi_joints_{jax.process_index()}.npy", data.joints)


# --- helpers -------------------------------------------------------------------------------------


def _env(devices: int, **extra: str) -> dict[str, str]:
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    # first: XLA stops reading at conftest's bare "intra_op_parallelism_threads=1"
    env.update(XLA_FLAGS=f"--xla_force_host_platform_device_count={devices} {flags}", JAX_PLATFORMS="cpu", **extra)
    return env


def _spawn(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    with open(log, "w") as out:
        return subprocess.Popen([sys.executable, "-u", str(HERE), *args], env=env, stdout=out,
                                stderr=subprocess.STDOUT)  # fmt: skip


def _wait(processes: list[subprocess.Popen], logs: list[Path], timeout: float = 900) -> None:
    """Wait for every worker; one failing ends the others (they would wait for it until a timeout)."""
    deadline = time.monotonic() + timeout
    try:
        while any(p.poll() is None for p in processes) and time.monotonic() < deadline:
            if any(p.returncode not in (None, 0) for p in processes):
                break
            time.sleep(0.5)
    finally:
        for p in processes:
            if p.poll() is None:
                p.kill()
                p.wait()
    for p, log in zip(processes, logs):
        assert p.returncode == 0, f"worker failed (exit {p.returncode}); its log {log}:\n{log.read_text()[-4000:]}"


def _params(path: Path) -> list[np.ndarray]:
    import equinox as eqx
    import jax

    from guided_jax.model import load_model

    return [np.asarray(leaf) for leaf in jax.tree.leaves(eqx.filter(load_model(path), eqx.is_array))]


def _assert_same_params(a: Path, b: Path) -> None:
    pa, pb = _params(a), _params(b)
    assert len(pa) == len(pb) and len(pa) > 10
    for x, y in zip(pa, pb):
        np.testing.assert_allclose(x, y, rtol=PARAM_RTOL, atol=PARAM_ATOL)


def _assert_same_dataset(a, b) -> None:
    np.testing.assert_allclose(a.joints, b.joints, rtol=0, atol=JOINT_ATOL)
    np.testing.assert_allclose(a.ee, b.ee, rtol=0, atol=JOINT_ATOL)
    assert a.metadata == b.metadata  # seed, backend, dropped count, settings


@pytest.fixture(scope="module")
def one_host(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("one_host")
    log = tmp / "worker.log"
    _wait([_spawn(["one_host", str(tmp)], _env(4), log)], [log])
    return tmp


# --- tests ---------------------------------------------------------------------------------------


def test_sharded_datagen_equals_one_device(one_host):
    import guided_jax as gj

    one, four = gj.Dataset.load(one_host / "one.npz"), gj.Dataset.load(one_host / "four.npz")
    assert len(one) == len(four) == EPISODES and one.metadata["backend"] == "mjx"
    assert np.abs(one.joints).max() > 0.1  # real motion, not zeros
    _assert_same_dataset(one, four)
    assert not (one_host / "four.npz.partial").exists()


def test_data_parallel_training_equals_one_device(one_host):
    _assert_same_params(one_host / "run_one" / "best.gjm", one_host / "run_four" / "best.gjm")
    logs = [json.loads((one_host / run / "log.jsonl").read_text()) for run in ("run_one", "run_four")]
    assert logs[0]["step"] == logs[1]["step"] == 4
    for key in ("loss", "val_nll", "lambda_rec"):
        assert logs[1][key] == pytest.approx(logs[0][key], rel=1e-4, abs=1e-4), key
    assert logs[0]["lambda_rec"] != pytest.approx(1.0)  # the steps did run (multipliers start at 1)


def test_batch_not_a_multiple_of_the_devices_is_refused(one_host):
    assert "multiple of the 4 devices" in json.loads((one_host / "errors.json").read_text())["batch"]


def test_two_hosts_equal_one_device(one_host, tmp_path):
    with socket.socket() as s:  # a free port for the coordinator
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    logs = [tmp_path / f"worker{i}.log" for i in range(2)]
    envs = [_env(2, JAX_COORDINATOR_ADDRESS=f"localhost:{port}", JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i))
            for i in range(2)]  # fmt: skip
    for env in envs:  # no persistent compilation cache: with a warm one this failed twice (Gloo's 30 s
        env.pop("JAX_COMPILATION_CACHE_DIR", None)  # deadline, one process far ahead), without it it passed
    processes = [_spawn(["multi_host", str(tmp_path), str(one_host / "one.npz")], envs[i], logs[i]) for i in range(2)]
    _wait(processes, logs)
    import guided_jax as gj

    _assert_same_params(one_host / "run_one" / "best.gjm", tmp_path / "run_multi" / "best.gjm")
    one, multi = gj.Dataset.load(one_host / "one.npz"), gj.Dataset.load(tmp_path / "multi.npz")
    _assert_same_dataset(one, multi)
    for i in range(2):  # every process returns the whole dataset
        np.testing.assert_allclose(np.load(tmp_path / f"multi_joints_{i}.npy"), one.joints, rtol=0, atol=JOINT_ATOL)
    assert not (tmp_path / "multi.npz.partial").exists()
    assert len((tmp_path / "run_multi" / "log.jsonl").read_text().splitlines()) == 1  # written by process 0 only


# --- cheap checks in this process (one device) ---------------------------------------------------


def test_device_choices_are_checked():
    import jax

    import guided_jax as gj
    from guided_jax import distributed as dist

    assert dist.resolve_mesh(None) is None
    mesh = dist.resolve_mesh(1)
    assert mesh.axis_names == ("data",) and dist.mesh_size(mesh) == 1
    assert dist.resolve_mesh(mesh) is mesh and dist.mesh_size(dist.resolve_mesh("all")) == jax.device_count()
    assert dist.process_rows(mesh, 8) == slice(0, 8)
    for bad in (0, -1, "some", 2.0, True):
        with pytest.raises(ValueError, match="devices must be"):
            dist.resolve_mesh(bad)
    with pytest.raises(ValueError, match="present"):
        dist.resolve_mesh(jax.device_count() + 1)
    with pytest.raises(ValueError, match="MJX backend"):
        gj.generate_dataset("panda", 4, backend="mujoco", devices=1)


def test_initialize_checks_its_environment(monkeypatch):
    from guided_jax import distributed as dist

    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES must be an integer"):
        dist.initialize()
    with pytest.raises(ValueError, match="process_id must be in"):
        dist.initialize(num_processes=2, process_id=2)


def test_cli_device_flags():
    from guided_jax.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["train", "--data", "d", "--out", "o", "--devices", "all"]).devices == "all"
    args = parser.parse_args(["datagen", "--out", "o", "--devices", "4", "--distributed"])
    assert args.devices == 4 and args.distributed
    assert parser.parse_args(["datagen", "--out", "o"]).devices is None
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--data", "d", "--out", "o", "--devices", "0"])


if __name__ == "__main__":
    {"one_host": worker_one_host, "multi_host": worker_multi_host}[sys.argv[1]](*map(Path, sys.argv[2:]))
