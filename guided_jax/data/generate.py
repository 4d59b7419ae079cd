"""``generate_dataset``: demonstrations of one robot, chunked, resumable, written atomically."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.sharding import Mesh
from tqdm.auto import tqdm

from guided_jax import __version__
from guided_jax.data.dataset import Dataset, write_atomically
from guided_jax.data.episodes import EpisodeConfig, sample_episodes, simulation_model, stable_mask
from guided_jax.distributed import Devices, broadcast_from_first, is_main, resolve_mesh
from guided_jax.errors import InvalidModelError
from guided_jax.robots import Robot, load_robot

Backend = Literal["auto", "mjx", "mujoco"]
BACKENDS = ("auto", "mjx", "mujoco")
CHUNK = 4096  # episodes simulated (and saved for resumption) at a time


def resolve_backend(backend: str) -> str:
    """``auto`` is MJX on an accelerator and MuJoCo C on a CPU (MJX on CPU is slow, README)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if backend == "auto":
        return "mujoco" if jax.default_backend() == "cpu" else "mjx"
    return backend


def make_simulator(
    backend: str, model: mujoco.MjModel, config: EpisodeConfig, threads: int | None = None, batch: int = CHUNK,
    mesh: Mesh | None = None,
):  # fmt: skip
    """The backend's simulator; MJX compiles one call of ``batch`` episodes (split over ``mesh``)."""
    if backend == "mjx":
        from guided_jax.data.backend_mjx import MjxSimulator

        return MjxSimulator(model, config, batch=batch, mesh=mesh)
    from guided_jax.data.backend_mujoco import MujocoSimulator

    return MujocoSimulator(model, config, threads=threads)


def model_fingerprint(model: mujoco.MjModel) -> str:
    """Hash of what determines an episode: kinematics, inertia, joints, servos, options."""
    digest = hashlib.sha256()
    for name in ("body_pos", "body_quat", "body_mass", "body_inertia", "body_ipos", "body_iquat",
                 "jnt_type", "jnt_axis", "jnt_pos", "jnt_range", "dof_damping", "dof_armature",
                 "dof_frictionloss", "actuator_gainprm", "actuator_biasprm", "site_pos"):  # fmt: skip
        digest.update(np.ascontiguousarray(getattr(model, name)).tobytes())
    digest.update(np.array([model.opt.timestep, model.opt.integrator]).tobytes())
    return digest.hexdigest()


@eqx.filter_jit
def _batched_fk(kinematics, q):
    return jax.vmap(kinematics)(q)


def _end_effector(robot: Robot, joints: np.ndarray) -> np.ndarray:
    """(n, T, dof) joints -> (n, T, 3) end-effector positions, float32, via ``robot.fk``."""
    flat = jnp.asarray(joints.reshape(-1, joints.shape[-1]), dtype=jnp.float32)
    return np.asarray(_batched_fk(robot.kinematics, flat)).reshape(*joints.shape[:2], 3)


def _check_output(out: Path) -> None:
    parent = out.parent if str(out.parent) else Path(".")
    if out.is_dir():
        raise IsADirectoryError(f"out {str(out)!r} is a folder; give a file path such as data/panda.npz")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise PermissionError(f"out {str(out)!r}: cannot create folder {str(parent)!r}: {err.strerror}") from err
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(f"out {str(out)!r}: folder {str(parent)!r} is not writable")


class _ChunkStore:
    """Finished chunks of an interrupted run, in ``<out>.partial/``; each file is atomic."""

    def __init__(self, out: Path, manifest: dict):
        self.folder = out.with_name(out.name + ".partial")
        self.folder.mkdir(exist_ok=True)
        manifest_path = self.folder / "manifest.json"
        text = json.dumps(manifest, sort_keys=True)
        if manifest_path.exists():
            if manifest_path.read_text() != text:
                raise ValueError(
                    f"{str(self.folder)!r} holds chunks of a run with other arguments "
                    "(robot, seed, backend, episode settings); rerun with those or delete the folder"
                )
        else:
            write_atomically(manifest_path, lambda f: f.write(text.encode()))

    def _path(self, index: int) -> Path:
        return self.folder / f"chunk_{index:05d}.npz"

    def load(self, index: int) -> tuple[np.ndarray, np.ndarray] | None:
        try:
            with np.load(self._path(index), allow_pickle=False) as chunk:
                return chunk["joints"], chunk["stable"]
        except (FileNotFoundError, ValueError, OSError, EOFError, KeyError):
            return None  # missing or damaged: simulate again

    def save(self, index: int, joints: np.ndarray, stable: np.ndarray) -> None:
        write_atomically(self._path(index), lambda f: np.savez(f, joints=joints, stable=stable))

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def generate_dataset(
    robot: Robot | str | os.PathLike,
    episodes: int = sum((20_000, 2_048, 2_048)),
    *,
    seed: int = 0,
    backend: Backend = "auto",
    config: EpisodeConfig | None = None,
    out: str | os.PathLike | None = None,
    chunk_size: int = CHUNK,
    threads: int | None = None,
    progress: bool = False,
    on_chunk: Callable[[int], None] | None = None,
    devices: Devices = None,
) -> Dataset:
    """Simulate ``episodes`` stable PD demonstrations of ``robot`` (see ``data.episodes``).

    Unstable episodes are dropped, counted in ``metadata["dropped"]`` and replaced by further
    draws, so the dataset has exactly ``episodes`` episodes. With ``out``, finished chunks are
    kept in ``<out>.partial/`` and an interrupted call resumes from them; the final file is
    written atomically and is the same, byte for byte, as that of an uninterrupted call.
    ``on_chunk(i)`` is called after chunk ``i`` is finished (a hook for progress and tests).
    ``chunk_size`` episodes are simulated at a time; MJX runs each chunk as one compiled call
    (on an H100, 16,384 per call ran 1.9x faster than 4,096: benchmarks/RESULTS.md).

    ``devices`` (MJX only): ``"all"``, a count or a ``jax.sharding.Mesh`` splits each chunk's
    episodes over the devices (``guided_jax.distributed``; in a multi-host run, over every
    host, each simulating its own share, process 0 writing the files). The dataset is the same
    as on one device: episode ``i`` depends only on ``(seed, i)``.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    if threads is not None and threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    robot = robot if isinstance(robot, Robot) else load_robot(robot)
    config = config or EpisodeConfig()
    backend = resolve_backend(backend)
    if devices is not None and backend != "mjx":
        raise ValueError(f"devices applies to the MJX backend (the {backend} backend uses threads); got backend "
                         f"{backend!r} with devices={devices!r}")  # fmt: skip
    mesh = resolve_mesh(devices)
    chunk_size = min(chunk_size, int(episodes))
    model = simulation_model(robot, config)
    out_path = Path(out) if out is not None else None
    main = is_main()  # in a multi-host run only process 0 writes
    if out_path is not None and main:
        _check_output(out_path)

    manifest = {
        "robot": robot.name,
        "model": model_fingerprint(model),
        "seed": int(seed),
        "backend": backend,
        "chunk_size": chunk_size,
        "config": dataclasses.asdict(config),
        "version": __version__,
    }
    store = _ChunkStore(out_path, manifest) if out_path is not None and main else None
    kept, dropped, total = [], 0, 0
    simulator = None
    desc = f"datagen {robot.name} ({backend})"
    bar = tqdm(total=int(episodes), disable=not (progress and main), unit="ep", desc=desc)
    try:
        index = 0
        while total < episodes:
            chunk = store.load(index) if store else None
            if jax.process_count() > 1:  # every process must take the same branch: process 0's
                chunk = _agree_on_chunk(chunk, (chunk_size, config.horizon, robot.dof))
            if chunk is None:
                simulator = simulator or make_simulator(backend, model, config, threads, batch=chunk_size, mesh=mesh)
                ids = np.arange(index * chunk_size, (index + 1) * chunk_size)
                qpos, qvel_max = simulator.simulate(sample_episodes(robot, config, seed, ids))
                stable = stable_mask(qpos, qvel_max, robot, config)
                joints = np.where(stable[:, None, None], qpos, 0.0).astype(np.float32)
                if store:
                    store.save(index, joints, stable)
            else:
                joints, stable = chunk
            if index == 0 and stable.mean() < 0.5:
                raise InvalidModelError(
                    f"{int((~stable).sum())} of {len(stable)} episodes of robot {robot.name!r} were unstable "
                    "(not finite, out of the joint range or too fast): check its gains and timestep"
                )
            take = min(int(stable.sum()), int(episodes) - total)
            kept.append(joints[stable][:take])
            # Dropped episodes are counted up to the last episode used (the last chunk stops early).
            finished = total + take == episodes
            used = np.flatnonzero(stable)[take - 1] + 1 if finished else len(stable)
            dropped += int((~stable[:used]).sum())
            total += take
            bar.update(take)
            if on_chunk:
                on_chunk(index)
            index += 1
    finally:
        bar.close()
        if simulator is not None:
            simulator.__exit__(None, None, None)

    joints = np.concatenate(kept)
    padded = np.zeros((len(joints), config.horizon, robot.padded_dim), dtype=np.float32)
    padded[..., : robot.dof] = joints
    metadata = {
        "seed": int(seed),
        "episodes": int(episodes),
        "dropped": dropped,
        "backend": backend,
        "dof": robot.dof,
        "dt": config.sample_interval,
        "timestep": config.timestep,
        "substeps": config.substeps,
        "kp": robot.kp.tolist(),
        "kv": robot.kv.tolist(),
        "joint_range": robot.joint_range.tolist(),
        "episode_config": dataclasses.asdict(config),
        "model_sha256": manifest["model"],
        "package_version": __version__,
    }
    metadata = json.loads(json.dumps(metadata))  # the form it has after a save/load round trip
    dataset = Dataset(padded, _end_effector(robot, joints), robot.name, metadata)
    if out_path is not None and main:
        dataset.save(out_path)
        store.remove()
    return dataset


def _agree_on_chunk(chunk, shape):
    """Process 0's resumed chunk (or ``None``) on every process of a multi-host run."""
    found = bool(broadcast_from_first(np.int32(chunk is not None)))
    if not found:
        return None
    joints, stable = chunk if chunk is not None else (np.zeros(shape, np.float32), np.zeros(shape[0], bool))
    joints, stable = broadcast_from_first((joints, stable.astype(np.int32)))
    return joints, stable.astype(bool)
