"""MJX backend: one jit-compiled ``vmap`` over a batch of episodes, ``lax.scan`` over samples
and over the physics substeps between samples (float32 on the default JAX device)."""

from __future__ import annotations

import functools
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
    """

    def __init__(self, model: mujoco.MjModel, config: EpisodeConfig, *, batch: int = BATCH, mesh: Mesh | None = None):
        self.mjx = _import_mjx()
        self.config, self.mesh = config, mesh
        # put_model's default device is jax.devices()[0]: in a multi-host run, another host's
        self.mx = self.mjx.put_model(model, device=None if mesh is None else jax.local_devices()[0])
        self.batch = batch
        if mesh is None:
            self._run = jax.jit(jax.vmap(functools.partial(_episode, self.mjx, self.mx, config)))
        else:  # episodes split along the mesh's 'data' axis, the model copied to every device
            self.batch = -(-batch // mesh_size(mesh)) * mesh_size(mesh)  # padding episodes are discarded
            self.mx, split = replicate(self.mx, mesh), data_sharding(mesh)
            # the model closed over, as above (as a jit argument it ran 2.5x slower on the CPU)
            episodes = jax.vmap(functools.partial(_episode, self.mjx, self.mx, config))
            self._run = jax.jit(episodes, in_shardings=(split,) * 4, out_shardings=split)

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
