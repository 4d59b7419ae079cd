"""Constrained ELBO training: one jit-compiled step, validation, checkpoints, resumption.

A run folder holds ``log.jsonl`` (one JSON line per evaluation), ``best.gjm`` (the model with
the best validation score, ``TrainConfig.checkpoint_metric``; a ``save_model`` file) and
``last.ckpt`` (model, optimiser state, multipliers and step; an interrupted run resumes from it).
Batches depend only on the seed and the step number, so a resumed run reaches the same
parameters as an uninterrupted one.

The step trains one flat vector of the CVAE's parameters (``ParameterVector``), and the
optimiser's state is over that vector: RAdam and the parameter update are then a few kernels
over ~64k floats, not several per parameter array (~300 arrays in the paper config). On an H100
that took the paper config's step from 30.8 to 10.6 ms (benchmarks/RESULTS.md, session 13).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh
from tqdm.auto import tqdm

from guided_jax import distributed as dist
from guided_jax.data.dataset import Dataset, write_atomically
from guided_jax.model import attention
from guided_jax.model.config import ModelConfig
from guided_jax.model.io import ModelFormatError, model_like, read_pytree, save_model, write_pytree
from guided_jax.model.trained import Normalizer, TrajectoryModel, init_model
from guided_jax.train.evaluate import reconstruction_errors, validation_terms
from guided_jax.train.losses import elbo_terms
from guided_jax.train.multipliers import Multipliers, init_multipliers, update_multipliers

CHECKPOINT_METRICS = ("val_nll", "recon_err_mean")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper appendix). ``None`` batch/mixup pick the paper's per space."""

    steps: int = 20_000
    batch_size: int | None = None  # 256 for end-effector data, 128 for joint data
    learning_rate: float = 5e-4
    # "constant" (the paper's), or "cosine": from learning_rate down to lr_final_fraction of it
    # at ``steps`` (so with cosine, ``steps`` also sets the schedule's length).
    lr_schedule: str = "constant"
    lr_final_fraction: float = 0.02
    betas: tuple[float, float] = (0.9, 0.999)
    rec_threshold: float = -3.0  # xi_rec: mean NLL per predicted scalar (normalised units), nats
    kl_threshold: float = 0.5  # xi_kl: mean KL per latent scalar, nats
    multiplier_rate: float = 0.01  # eta
    multiplier_bounds: tuple[float, float] = (1e-2, 1e2)
    mixup: bool | None = None  # on for joint data
    mixup_alpha: float = 0.4
    input_noise: float = 0.0  # std of the perturbation of decoder inputs (normalised units)
    # beta of the beta-NLL: the reconstruction gradient weighted by std**(2 beta) (losses.beta_weighted);
    # 0 is the paper's Gaussian NLL
    nll_beta: float = 0.0
    # parallel scheduled sampling (losses.elbo_terms): gradient-free teacher-forced passes whose
    # predicted means replace the decoder's inputs, each step with probability rollout_mix; 0: off
    rollout_passes: int = 0
    rollout_mix: float = 1.0
    eval_every: int = 500
    eval_size: int = 256  # validation trajectories decoded autoregressively for the error
    # what picks best.gjm, lowest wins: "val_nll" (rec + KL, nats per trajectory) or
    # "recon_err_mean" (posterior-mean autoregressive error over the eval_size trajectories;
    # m or rad). Late in a run the KL can rise above xi_kl while the reconstruction still
    # improves, so the NLL's best step can come long before the best reconstruction's.
    checkpoint_metric: str = "val_nll"
    # attention in the training step as one Pallas kernel per head (model/fused_attention.py);
    # None: on GPUs. It changes how, not what, the step computes (a resumed run may differ).
    fused_attention: bool | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("steps", "eval_every", "eval_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {self.batch_size}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if not 0 <= self.nll_beta <= 1:
            raise ValueError(f"nll_beta must be in [0, 1], got {self.nll_beta}")
        if self.rollout_passes < 0:
            raise ValueError(f"rollout_passes must be >= 0, got {self.rollout_passes}")
        if not 0 <= self.rollout_mix <= 1:
            raise ValueError(f"rollout_mix must be in [0, 1], got {self.rollout_mix}")
        if not 0 <= self.lr_final_fraction <= 1:
            raise ValueError(f"lr_final_fraction must be in [0, 1], got {self.lr_final_fraction}")
        if self.checkpoint_metric not in CHECKPOINT_METRICS:
            raise ValueError(f"checkpoint_metric must be one of {CHECKPOINT_METRICS}, got {self.checkpoint_metric!r}")

    def resolved(self, space: str) -> "TrainConfig":
        return dataclasses.replace(
            self,
            batch_size=self.batch_size or (128 if space == "joint" else 256),
            mixup=(space == "joint") if self.mixup is None else self.mixup,
        )


def space_array(data: Dataset, space: str) -> np.ndarray:
    if space == "ee":
        return data.ee
    if space == "joint":
        return data.joints
    raise ValueError(f"space must be 'ee' or 'joint', got {space!r}")


def learning_rate(cfg: TrainConfig) -> float | optax.Schedule:
    """RAdam's step size: a constant, or a schedule of the step number (cosine decay)."""
    if cfg.lr_schedule == "cosine":
        return optax.cosine_decay_schedule(cfg.learning_rate, cfg.steps, alpha=cfg.lr_final_fraction)
    return cfg.learning_rate


def _optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    return optax.radam(learning_rate(cfg), b1=cfg.betas[0], b2=cfg.betas[1])


def _batch_indices(key, step, n: int, batch: int):
    """Indices of the batch at ``step``: a fresh permutation of the training set per epoch."""
    per_epoch = max(n // batch, 1)
    perm = jax.random.permutation(jax.random.fold_in(key, step // per_epoch), n)
    return jax.lax.dynamic_slice_in_dim(perm, (step % per_epoch) * batch, min(batch, n))


def _mixup(key, x, alpha: float):
    """Convex combinations of trajectory pairs (mixup), weights ~ Beta(alpha, alpha)."""
    k1, k2 = jax.random.split(key)
    weight = jax.random.beta(k1, alpha, alpha, (x.shape[0], 1, 1))
    return weight * x + (1 - weight) * x[jax.random.permutation(k2, x.shape[0])]


class ParameterVector:
    """The float arrays of an Equinox module (the CVAE) as one float32 vector (P,), and back.

    ``flatten(module)`` -> (P,); ``module(flat)`` is the module with those parameters (its static
    fields and any non-float arrays as in the module given here).
    """

    def __init__(self, module: eqx.Module):
        params, self._static = eqx.partition(module, eqx.is_inexact_array)
        if any(leaf.dtype != jnp.float32 for leaf in jax.tree.leaves(params)):
            raise ValueError("ParameterVector needs float32 parameters")
        flat, self._unravel = jax.flatten_util.ravel_pytree(params)
        self.size = flat.shape[0]

    def flatten(self, module: eqx.Module) -> jax.Array:
        return jax.flatten_util.ravel_pytree(eqx.filter(module, eqx.is_inexact_array))[0]

    def module(self, flat: jax.Array):
        return eqx.combine(self._unravel(flat), self._static)


def make_train_step(cfg: TrainConfig, train_x: jax.Array, model: TrajectoryModel, mesh: Mesh | None = None):
    """``(optimizer, step_fn, vector)``: the jit-compiled step ``step_fn(params, opt_state, lam,
    step) -> (params, opt_state, lam, metrics)`` on the CVAE's flat parameters ``params =
    vector.flatten(model.cvae)`` (a ``ParameterVector``; ``opt_state = optimizer.init(params)``).
    ``model`` gives the structure and the normaliser, which the step applies to each batch.

    With ``mesh`` (``guided_jax.distributed``): data parallel. Each step's batch is split along
    the mesh's ``data`` axis (each process puts only its own rows on its devices), the model,
    optimiser state and multipliers must be replicated over the mesh (``replicate``), and XLA
    reduces the gradients across devices. ``step`` is then a Python int, and the batch is the
    same as without a mesh: the index draw is the same computation, on the host's CPU.
    """
    optimizer, vector = _optimizer(cfg), ParameterVector(model.cvae)
    data_key, noise_key = jax.random.split(jax.random.key(cfg.seed))
    n, normalizer = train_x.shape[0], model.normalizer

    def loss_fn(cvae, lam, x, key):
        keys = jax.random.split(key, x.shape[0])
        terms = functools.partial(
            elbo_terms, input_noise=cfg.input_noise, nll_beta=cfg.nll_beta,
            rollout_passes=cfg.rollout_passes, rollout_mix=cfg.rollout_mix,
        )  # fmt: skip
        rec, kl = jax.vmap(lambda xi, ki: terms(cvae, xi, key=ki))(x, keys)
        rec, kl = rec.mean(), kl.mean()
        c = cvae.config
        n_rec, n_kl = (x.shape[1] - 2) * c.data_dim, c.num_latents * c.latent_dim
        loss = lam.rec * rec * n_rec + lam.kl * kl * n_kl  # totals: equal multipliers give the ELBO
        return loss, (rec, kl)

    def update(params: jax.Array, opt_state, lam: Multipliers, x, step):
        key = jax.random.fold_in(noise_key, step)
        if cfg.mixup:
            x = _mixup(jax.random.fold_in(key, 1), x, cfg.mixup_alpha)
        x = normalizer.encode(x)
        flat_loss = lambda p: loss_fn(vector.module(p), lam, x, key)  # noqa: E731
        with attention.fused_kernel(cfg.fused_attention):  # read while the step is traced (None: on GPUs)
            (loss, (rec, kl)), grads = jax.value_and_grad(flat_loss, has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        lam = update_multipliers(
            lam, jax.lax.stop_gradient(rec), jax.lax.stop_gradient(kl), rec_threshold=cfg.rec_threshold,
            kl_threshold=cfg.kl_threshold, rate=cfg.multiplier_rate, bounds=cfg.multiplier_bounds,
        )  # fmt: skip
        return params + updates, opt_state, lam, {"loss": loss, "rec": rec, "kl": kl}

    @jax.jit
    def step_fn(params: jax.Array, opt_state, lam: Multipliers, step):
        return update(params, opt_state, lam, train_x[_batch_indices(data_key, step, n, cfg.batch_size)], step)

    if mesh is None:
        return optimizer, step_fn, vector
    return optimizer, _data_parallel(cfg, update, np.asarray(train_x), mesh), vector


def _data_parallel(cfg: TrainConfig, update, train_x: np.ndarray, mesh: Mesh):
    """``update`` on batches split along ``data``; parameters and outputs replicated."""
    n, batch = train_x.shape[0], min(cfg.batch_size, train_x.shape[0])
    if batch % dist.mesh_size(mesh):
        raise ValueError(f"batch_size {batch} must be a multiple of the {dist.mesh_size(mesh)} devices of the mesh")
    rows, per_epoch = dist.process_rows(mesh, batch), max(n // batch, 1)
    cpu = jax.local_devices(backend="cpu")[0]
    with jax.default_device(cpu):
        data_key = jax.random.split(jax.random.key(cfg.seed))[0]  # as in make_train_step
        permutation = jax.jit(lambda epoch: jax.random.permutation(jax.random.fold_in(data_key, epoch), n))
    cache: dict[int, np.ndarray] = {}

    def indices(step: int) -> np.ndarray:  # = _batch_indices(data_key, step, n, batch), one epoch cached
        epoch = step // per_epoch
        if epoch not in cache:
            cache.clear()
            with jax.default_device(cpu):
                cache[epoch] = np.asarray(permutation(epoch))
        start = (step % per_epoch) * batch
        return cache[epoch][start : start + batch]

    whole = dist.replicated(mesh)

    @eqx.filter_jit
    def sharded_step(params, opt_state, lam, x, step):
        out = update(params, opt_state, lam, jax.lax.with_sharding_constraint(x, dist.data_sharding(mesh)), step)
        arrays, static = eqx.partition(out, eqx.is_array)
        return eqx.combine(jax.lax.with_sharding_constraint(arrays, whole), static)

    def step_fn(params: jax.Array, opt_state, lam: Multipliers, step: int):
        step = int(step)
        x = dist.shard_rows(train_x[indices(step)[rows]], mesh, batch)  # this process's rows only
        return sharded_step(params, opt_state, lam, x, jnp.asarray(step, jnp.int32))

    return step_fn


# 2: the optimiser state is over one flat parameter vector (ParameterVector); 1 (no field): per array
CHECKPOINT_FORMAT = 2


def _ckpt_header(model_header: dict, cfg: TrainConfig, step: int, best: float) -> dict:
    return {"kind": "checkpoint", "format": CHECKPOINT_FORMAT, "model": model_header, "train_config": _jsonable(cfg),
            "step": step, "best": best}  # fmt: skip


def _jsonable(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def train(
    data: Dataset | tuple[np.ndarray, np.ndarray],
    *,
    space: str,
    model_config: ModelConfig,
    train_config: TrainConfig = TrainConfig(),
    out: str | os.PathLike,
    robot: str | None = None,
    split: tuple[int | None, int, int] = (20_000, 2_048, 2_048),
    progress: bool = False,
    on_eval: Callable[[dict[str, Any]], None] | None = None,
    metadata: dict[str, Any] | None = None,
    max_seconds: float | None = None,
    devices: dist.Devices = None,
) -> TrajectoryModel:
    """Train a CVAE on ``data`` (a Dataset, split by ``split``; or ``(train, val)`` arrays in
    physical units, (N, T, d), described by ``metadata``) and return the best model on
    validation (``train_config.checkpoint_metric``).

    A run folder ``out`` with a ``last.ckpt`` of the same settings is resumed; ``steps`` is the
    total to reach (with a constant learning rate it may change between calls).
    ``on_eval(metrics)`` is called after each evaluation and checkpoint. ``max_seconds`` (wall
    clock of this call) ends the run early at an evaluation, checkpointed: rerunning resumes it.
    Batches depend only on (seed, step), so a run cut this way and resumed equals an
    uninterrupted one.

    ``devices``: ``"all"``, a count or a ``jax.sharding.Mesh`` trains data parallel
    (``make_train_step``; ``batch_size`` a multiple of the device count); the parameters after
    each step equal those on one device up to float32 summation order. In a multi-host run
    (``guided_jax.distributed.initialize``) every process calls ``train`` with the same data
    and ``out`` on storage all hosts see; process 0 writes the files.
    """
    cfg = train_config.resolved(space)
    mesh = dist.resolve_mesh(devices)
    if isinstance(data, Dataset):
        train_set, val_set, _ = data.split(*split)
        train_np, val_np = space_array(train_set, space), space_array(val_set, space)
        robot = robot or data.robot
        extra = {"dataset": data.metadata, "robot": data.robot, "split": list(split)}
    else:
        train_np, val_np = data
        extra = dict(metadata or {})
    if train_np.shape[-1] != model_config.data_dim:
        raise ValueError(f"{space} data have {train_np.shape[-1]} dimensions; model_config.data_dim is "
                         f"{model_config.data_dim}")  # fmt: skip
    if train_np.shape[1] > model_config.max_horizon:
        raise ValueError(f"trajectories of {train_np.shape[1]} samples exceed max_horizon {model_config.max_horizon}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path, log_path, best_path = out / "last.ckpt", out / "log.jsonl", out / "best.gjm"

    model = init_model(model_config, space=space, robot=robot or "unknown", normalizer=Normalizer.fit(train_np),
                       key=jax.random.key(cfg.seed))  # fmt: skip
    train_x = jnp.asarray(train_np, jnp.float32) if mesh is None else np.asarray(train_np, np.float32)
    opt_state = _optimizer(cfg).init(ParameterVector(model.cvae).flatten(model.cvae))
    lam, step, best = init_multipliers(), 0, math.inf
    model_header = {"config": model_config.to_dict(), "space": space, "robot": model.robot}
    if ckpt_path.exists():
        header, (model, opt_state, lam) = _load_checkpoint(ckpt_path, model_header, cfg, (model, opt_state, lam))
        step, best = header["step"], header["best"]
        if dist.is_main():
            _truncate_log(log_path, step)
    # after the checkpoint: the step normalises batches with the normaliser the run saves
    _, step_fn, vector = make_train_step(cfg, train_x, model, mesh)

    val_x = jnp.asarray(val_np, jnp.float32)
    params = vector.flatten(model.cvae)
    if mesh is not None:
        params, opt_state, lam, val_x, model = dist.replicate((params, opt_state, lam, val_x, model), mesh)
    eval_x = val_x[: cfg.eval_size]
    bar = tqdm(total=cfg.steps, initial=step, disable=not (progress and dist.is_main()), unit="step",
               desc=f"train {out.name}")  # fmt: skip
    window: list[dict] = []
    started = time.perf_counter()
    try:
        while step < cfg.steps:
            step_arg = jnp.asarray(step) if mesh is None else step
            params, opt_state, lam, metrics = step_fn(params, opt_state, lam, step_arg)
            step += 1
            window.append(metrics)
            bar.update(1)
            if step % cfg.eval_every == 0 or step == cfg.steps:
                model = eqx.tree_at(lambda m: m.cvae, model, vector.module(params))
                rec, kl = validation_terms(model.cvae, model.normalizer.encode(val_x), jax.random.key(1))
                c = model_config
                val_nll = float(rec) * (val_x.shape[1] - 2) * c.data_dim + float(kl) * c.num_latents * c.latent_dim
                record = {
                    "step": step,
                    **{k: float(np.mean([float(m[k]) for m in window])) for k in ("loss", "rec", "kl")},
                    "lambda_rec": float(lam.rec),
                    "lambda_kl": float(lam.kl),
                    "val_rec": float(rec),
                    "val_kl": float(kl),
                    "val_nll": val_nll,
                    **{k: float(v) for k, v in reconstruction_errors(model, eval_x).items()},
                    "seconds": time.perf_counter() - started,
                }
                window = []
                if not math.isfinite(record["loss"]):
                    raise FloatingPointError(f"training diverged at step {step}: loss {record['loss']}")
                score = record[cfg.checkpoint_metric]
                if score < best:
                    best = score
                    if dist.is_main():
                        save_model(best_path, model, extra={**extra, "step": step, "val_nll": val_nll,
                                                             cfg.checkpoint_metric: score,
                                                             "train_config": _jsonable(cfg)})  # fmt: skip
                if dist.is_main():
                    write_pytree(ckpt_path, _ckpt_header(model_header, cfg, step, best), (model, opt_state, lam))
                    with open(log_path, "a") as log:
                        log.write(json.dumps(record) + "\n")
                bar.set_postfix(rec=f"{record['rec']:.3f}", kl=f"{record['kl']:.3f}", val=f"{val_nll:.1f}")
                if on_eval:
                    on_eval(record)
                stop = max_seconds is not None and time.perf_counter() - started > max_seconds
                if bool(dist.broadcast_from_first(np.int32(stop))):  # process 0's clock decides for all
                    break
    finally:
        bar.close()
    dist.barrier("guided_jax.train: best model written")
    from guided_jax.model.io import load_model

    return load_model(best_path)


_RESUMABLE_CHANGES = ("fused_attention",)  # settings a resumed run may change: how, not what, it computes


def _load_checkpoint(path: Path, model_header: dict, cfg: TrainConfig, like):
    def like_from_header(header):
        if header.get("kind") != "checkpoint":
            raise ModelFormatError(f"{str(path)!r} is not a training checkpoint")
        if header.get("format", 1) != CHECKPOINT_FORMAT:
            raise ModelFormatError(
                f"{str(path)!r} is a checkpoint of format {header.get('format', 1)} (an older guided_jax, "
                f"optimiser state per parameter array); this version resumes format {CHECKPOINT_FORMAT} only. "
                "Use another --out, or take the model from its best.gjm"
            )
        # Fields added to TrainConfig after a checkpoint was written take their defaults.
        defaults = _jsonable(TrainConfig())
        wanted = {k: v for k, v in _jsonable(cfg).items()
                  if k not in _RESUMABLE_CHANGES and (k != "steps" or cfg.lr_schedule != "constant")}  # fmt: skip
        saved = {k: header["train_config"].get(k, defaults[k]) for k in wanted}
        if header["model"] != model_header or saved != wanted:
            raise ValueError(
                f"{str(path)!r} belongs to a run with other settings; use another --out or the same settings"
            )
        model_like(header["model"])
        return like

    return read_pytree(path, like_from_header)


def _truncate_log(log_path: Path, step: int) -> None:
    """Drop log lines written after the checkpoint (an interrupted evaluation)."""
    if not log_path.exists():
        return
    lines = [line for line in log_path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
    write_atomically(log_path, lambda f: f.write("".join(line + "\n" for line in lines).encode()))
