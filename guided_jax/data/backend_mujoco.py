"""MuJoCo C backend: episodes simulated by ``mujoco.rollout`` on a pool of threads (float64)."""

from __future__ import annotations

import os

import mujoco
import numpy as np
from mujoco import rollout

from guided_jax.data.episodes import EpisodeConfig, EpisodeParams, targets_per_sample

_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
_BATCH = 1024  # episodes per rollout call: bounds the (batch, steps, state) buffer to ~40 MB


class MujocoSimulator:
    """Simulates batches of episodes of one model; reuses its thread pool and MjData."""

    def __init__(self, model: mujoco.MjModel, config: EpisodeConfig, *, threads: int | None = None):
        self.model, self.config = model, config
        self.threads = threads or os.cpu_count() or 1
        self._datas = [mujoco.MjData(model) for _ in range(self.threads)]
        self._pool = rollout.Rollout(nthread=self.threads)
        self._nstate = mujoco.mj_stateSize(model, _STATE_SPEC)

    def close(self) -> None:
        self._pool.close()

    def __enter__(self) -> "MujocoSimulator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _initial_states(self, start: np.ndarray) -> np.ndarray:
        data = self._datas[0]
        states = np.empty((len(start), self._nstate))
        for row, q in zip(states, start):
            mujoco.mj_resetData(self.model, data)
            data.qpos[:] = q
            mujoco.mj_getState(self.model, data, row, _STATE_SPEC)
        return states

    def simulate(self, params: EpisodeParams) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions (n, horizon, dof) and the largest |joint speed| (n,) of each episode."""
        cfg, nq, nv = self.config, self.model.nq, self.model.nv
        qpos = np.empty((len(params), cfg.horizon, nq))
        qvel_max = np.empty(len(params))
        for lo in range(0, len(params), _BATCH):
            hi = min(lo + _BATCH, len(params))
            targets = targets_per_sample(_slice(params, lo, hi), cfg)
            control = np.repeat(targets, cfg.substeps, axis=1)  # (n, physics_steps, nu)
            state = np.empty((hi - lo, cfg.physics_steps, self._nstate))
            self._pool.rollout(
                [self.model] * (hi - lo),
                self._datas,
                self._initial_states(params.start[lo:hi]),
                np.ascontiguousarray(control),
                skip_checks=True,
                nstep=cfg.physics_steps,
                state=state,
                sensordata=np.empty((hi - lo, cfg.physics_steps, self.model.nsensordata)),
            )
            # state columns: [time, qpos (nq), qvel (nv), ...]; row s is the state after step s.
            qpos[lo:hi, 0] = params.start[lo:hi]
            qpos[lo:hi, 1:] = state[:, cfg.substeps - 1 :: cfg.substeps, 1 : 1 + nq]
            qvel_max[lo:hi] = np.abs(state[:, :, 1 + nq : 1 + nq + nv]).max(axis=(1, 2))
        return qpos, qvel_max


def _slice(params: EpisodeParams, lo: int, hi: int) -> EpisodeParams:
    return EpisodeParams(*(getattr(params, f)[lo:hi] for f in ("index", "start", "goal", "via", "via_steps")))
