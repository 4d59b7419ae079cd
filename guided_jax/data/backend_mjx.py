"""MJX backend: one jit-compiled ``vmap`` over a batch of episodes, ``lax.scan`` over samples
and over the physics substeps between samples (float32 on the default JAX device)."""

from __future__ import annotations

import functools
import hashlib
import logging

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.sharding import Mesh

from guided_jax.data.episodes import EpisodeConfig, EpisodeParams
from guided_jax.distributed import data_sharding, gather, mesh_size, process_rows, replicate, shard_rows

BATCH = 4096  # episodes per compiled call; larger requests are chunked into calls of this size


def _import_mjx():
    # mujoco.mjx logs a warning when its optional Warp backend is missing; we only use JAX.
    logger = logging.getLogger()
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        from mujoco import mjx
    finally:
        logger.setLevel(level)
    return mjx


class MjxSimulator:
    """Simulates batches of episodes of one model with MJX; compiles once per batch size.

    With ``mesh`` (``guided_jax.distributed``), each call's episodes are split over the mesh's
    devices (and hosts); the batch is rounded up to a multiple of the device count, the padding
    episodes discarded. An episode's result does not depend on which device simulates it.
    Simulators of the same model, config, batch and mesh share one compiled program
    (``_program``): a dataset resumed in the same process does not compile again.
    """

    def __init__(self, model: mujoco.MjModel, config: EpisodeConfig, *, batch: int = BATCH, mesh: Mesh | None = None):
        self.mesh = mesh
        self.batch = batch if mesh is None else -(-batch // mesh_size(mesh)) * mesh_size(mesh)  # padding discarded
        self._run = _program(model, config, self.batch, mesh)

    def __enter__(self) -> "MjxSimulator":
        return self

    def __exit__(self, *exc) -> None:
        pass

    def simulate(self, params: EpisodeParams) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions (n, horizon, dof) and the largest |joint speed| (n,) of each episode."""
        n = len(params)
        qpos, qvel_max = [], []
        for lo in range(0, n, self.batch):
            hi = min(lo + self.batch, n)
            size = self.batch if n > self.batch or self.mesh is not None else n  # pad to the compiled size
            arrays = [np.asarray(a[lo:hi], dtype=np.float32) for a in (params.start, params.goal, params.via)]
            steps = np.asarray(params.via_steps[lo:hi], dtype=np.int32)
            pad = size - (hi - lo)
            arrays = [np.concatenate([a, np.repeat(a[-1:], pad, 0)]) for a in arrays]
            steps = np.concatenate([steps, np.repeat(steps[-1:], pad)])
            inputs = (*arrays, steps)
            if self.mesh is not None:  # each process puts only its own episodes on its devices
                rows = process_rows(self.mesh, size)
                inputs = tuple(shard_rows(a[rows], self.mesh, size) for a in inputs)
            q, v = self._run(*inputs)
            qpos.append(gather(q)[: hi - lo])
            qvel_max.append(gather(v)[: hi - lo])
        return np.concatenate(qpos).astype(np.float64), np.concatenate(qvel_max).astype(np.float64)


_PROGRAMS: dict[tuple, object] = {}  # (model digest, config, batch, mesh) -> jitted episodes, the latest few
_KEEP_PROGRAMS = 4


def _model_digest(model: mujoco.MjModel) -> str:
    """SHA-256 of the whole compiled model (``mj_saveModel``): what the program closes over."""
    buffer = np.empty(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return hashlib.sha256(buffer.tobytes()).hexdigest()


def _program(model: mujoco.MjModel, config: EpisodeConfig, batch: int, mesh: Mesh | None):
    """The jitted ``vmap`` of ``_episode`` over ``batch`` episodes of ``model`` (split over ``mesh``),
    one per model, config, batch and mesh: made once, so XLA compiles it once per process."""
    key = (_model_digest(model), config, batch, mesh)
    if key not in _PROGRAMS:
        mjx = _import_mjx()
        # put_model's default device is jax.devices()[0]: in a multi-host run, another host's
        mx = mjx.put_model(model, device=None if mesh is None else jax.local_devices()[0])
        # the model closed over (as a jit argument it ran 2.5x slower on the CPU)
        if mesh is None:
            run = jax.jit(jax.vmap(functools.partial(_episode, mjx, mx, config)))
        else:  # episodes split along the mesh's 'data' axis, the model copied to every device
            mx, split = replicate(mx, mesh), data_sharding(mesh)
            episodes = jax.vmap(functools.partial(_episode, mjx, mx, config))
            run = jax.jit(episodes, in_shardings=(split,) * 4, out_shardings=split)
        while len(_PROGRAMS) >= _KEEP_PROGRAMS:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))  # the oldest
        _PROGRAMS[key] = run
    return _PROGRAMS[key]


def _episode(mjx, mx, config: EpisodeConfig, start, goal, via, via_steps):
    """One episode: joint positions (horizon, nq) and max |qvel| (scalar)."""
    data = mjx.make_data(mx).replace(qpos=start)

    def physics_step(carry, _):
        d, speed = carry
        d = mjx.step(mx, d)
        return (d, jnp.maximum(speed, jnp.abs(d.qvel).max())), None

    def sample_interval(carry, interval):
        d, speed = carry
        d = d.replace(ctrl=jnp.where(interval < via_steps, via, goal))
        (d, speed), _ = jax.lax.scan(physics_step, (d, speed), None, length=config.substeps)
        return (d, speed), d.qpos

    (_, speed), qpos = jax.lax.scan(sample_interval, (data, jnp.float32(0)), jnp.arange(config.horizon - 1))
    return jnp.concatenate([start[None], qpos]), speed
