"""Training: the ELBO terms, the multiplier rule, overfitting, checkpoints and resumption."""

import dataclasses
import json
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import guided_jax as gj
from guided_jax.cli import main
from guided_jax.model import load_model, tiny_config
from guided_jax.model.io import read_header
from guided_jax.train import (
    TrainConfig,
    elbo_terms,
    gaussian_nll,
    init_multipliers,
    kl_diag_gaussians,
    loop,
    reconstruction_errors,
    train,
    update_multipliers,
)
from guided_jax.train.evaluate import greedy_decode
from guided_jax.train.loop import ParameterVector, learning_rate, make_train_step
from guided_jax.train.losses import beta_weighted

FAST = dict(eval_size=4, batch_size=8, learning_rate=3e-3)


@pytest.fixture(scope="module")
def trajectories():
    data = gj.generate_dataset(
        "panda", 24, seed=0, backend="mujoco", config=gj.EpisodeConfig(horizon=16, via_steps=(2, 6))
    )
    return data


def test_gaussian_nll_and_kl_closed_forms():
    assert float(gaussian_nll(jnp.array(1.0), jnp.array(1.0), jnp.array(1.0))) == pytest.approx(
        0.5 * math.log(2 * math.pi)
    )
    mean, std = jnp.array([0.3, -1.0]), jnp.array([0.5, 2.0])
    np.testing.assert_allclose(kl_diag_gaussians(mean, std, mean, std), 0.0, atol=1e-7)
    # KL(N(1, 2²) || N(0, 1)) = log(1/2) + (4 + 1) / 2 - 1/2
    expected = math.log(0.5) + 2.5 - 0.5
    assert float(kl_diag_gaussians(jnp.array(1.0), jnp.array(2.0), jnp.array(0.0), jnp.array(1.0))) == pytest.approx(
        expected, rel=1e-6
    )
    # and by Monte Carlo
    z = 1.0 + 2.0 * jax.random.normal(jax.random.key(0), (200_000,))
    mc = jnp.mean(gaussian_nll(z, 0.0, 1.0) - gaussian_nll(z, 1.0, 2.0))
    assert float(mc) == pytest.approx(expected, abs=0.02)


def test_beta_nll_keeps_the_value_and_reweights_the_mean_gradient():
    x = jax.random.normal(jax.random.key(0), (6, 3))
    mean, std = jax.random.normal(jax.random.key(1), (6, 3)), jnp.exp(jax.random.normal(jax.random.key(2), (6, 3)))

    def loss(mean, beta):
        return beta_weighted(gaussian_nll(x, mean, std), std, beta)

    nll = float(gaussian_nll(x, mean, std).mean())
    for beta in (0.0, 0.5, 1.0):
        assert float(loss(mean, beta)) == pytest.approx(nll, rel=1e-6)  # the value is the NLL's
    np.testing.assert_allclose(jax.grad(loss)(mean, 0.0), (mean - x) / std**2 / x.size, rtol=1e-5)
    # beta 1: the squared error's gradient, the weights normalised to mean 1
    np.testing.assert_allclose(jax.grad(loss)(mean, 1.0), (mean - x) / jnp.sum(std**2), rtol=1e-5)
    with pytest.raises(ValueError, match="nll_beta must be in"):
        TrainConfig(nll_beta=1.5)


def test_violated_constraint_raises_its_multiplier():
    lam = init_multipliers(1.0, 1.0)
    kwargs = dict(rec_threshold=-2.0, kl_threshold=0.5, rate=0.1, bounds=(0.01, 100.0))
    up = update_multipliers(lam, jnp.array(-1.0), jnp.array(0.2), **kwargs)  # rec violated, KL satisfied
    assert float(up.rec) > 1.0 and float(up.kl) < 1.0
    assert float(up.rec) == pytest.approx(math.exp(0.1 * 1.0))
    down = update_multipliers(lam, jnp.array(-3.0), jnp.array(0.9), **kwargs)  # the other way round
    assert float(down.rec) < 1.0 and float(down.kl) > 1.0
    for _ in range(200):
        lam = update_multipliers(lam, jnp.array(10.0), jnp.array(-10.0), **kwargs)
    assert float(lam.rec) == pytest.approx(100.0) and float(lam.kl) == pytest.approx(0.01)


def test_tiny_model_overfits_a_handful_of_trajectories(tmp_path, trajectories):
    x = trajectories.ee[:4]
    # lr 1e-3, not FAST's 3e-3: at 3e-3 the run is chaotic, and float rounding alone (XLA's threads,
    # the parameter layout) moved the teacher-forced error after 600 steps between 0.004 and 0.022 m
    cfg = TrainConfig(steps=600, eval_every=600, rec_threshold=-6.0, **{**FAST, "learning_rate": 1e-3})
    untrained = gj.model.init_model(tiny_config(3), space="ee", robot="panda", key=jax.random.key(0))
    untrained = eqx.tree_at(lambda m: m.normalizer, untrained, gj.model.Normalizer.fit(x))
    model = train((x, x), space="ee", model_config=tiny_config(3), train_config=cfg, out=tmp_path / "run")

    def one_step_error(m):  # teacher-forced mean prediction error, metres
        xn = m.normalizer.encode(jnp.asarray(x))
        z = jax.vmap(m.cvae.posterior)(xn)[0]
        mean = jax.vmap(m.cvae.teacher_forced)(xn, z)[0]
        return float(jnp.linalg.norm(m.normalizer.decode(mean) - x[:, 1:-1], axis=-1).mean())

    before, after = one_step_error(untrained), one_step_error(model)
    assert after < before / 5, (before, after)
    ar_before = float(reconstruction_errors(untrained, jnp.asarray(x))["recon_err_mean"])
    ar_after = float(reconstruction_errors(model, jnp.asarray(x))["recon_err_mean"])
    assert ar_after < ar_before / 2, (ar_before, ar_after)


def test_input_noise_perturbs_only_the_decoder_inputs(trajectories):
    model = gj.model.init_model(tiny_config(3), space="ee", robot="panda", key=jax.random.key(2))
    x = model.normalizer.encode(jnp.asarray(trajectories.ee[0]))
    clean = elbo_terms(model.cvae, x, key=jax.random.key(3))
    noisy = elbo_terms(model.cvae, x, key=jax.random.key(3), input_noise=0.1)
    assert float(noisy[1]) == float(clean[1])  # the encoders see clean data: same KL
    assert float(noisy[0]) != float(clean[0])
    z = model.cvae.posterior(x)[0]
    same_inputs = model.cvae.teacher_forced(x, z, inputs=x)[0]
    np.testing.assert_array_equal(same_inputs, model.cvae.teacher_forced(x, z)[0])


def test_rollout_passes_feed_the_decoder_its_own_means_without_their_gradient(trajectories):
    model = gj.model.init_model(tiny_config(3), space="ee", robot="panda", key=jax.random.key(2))
    cvae, key = model.cvae, jax.random.key(3)
    x = model.normalizer.encode(jnp.asarray(trajectories.ee[0]))
    assert elbo_terms(cvae, x, key=key, rollout_passes=0) == elbo_terms(cvae, x, key=key)
    assert elbo_terms(cvae, x, key=key, rollout_passes=2, rollout_mix=0.0) == elbo_terms(cvae, x, key=key)

    def by_hand(c, passes):  # the same latent sample; each pass's means, held constant, as the next inputs
        mean_q, std_q = c.posterior(x)
        z = mean_q + std_q * jax.random.normal(jax.random.split(key)[0], mean_q.shape)
        inputs = x
        for _ in range(passes):
            inputs = x.at[1:-1].set(jax.lax.stop_gradient(c.teacher_forced(x, z, inputs=inputs)[0]))
        mean, std = c.teacher_forced(x, z, inputs=inputs)
        return gaussian_nll(x[1:-1], mean, std).mean()

    for passes in (1, 2):
        rec = elbo_terms(cvae, x, key=key, rollout_passes=passes)[0]
        np.testing.assert_allclose(rec, by_hand(cvae, passes), rtol=1e-6)
        assert abs(float(rec) - float(by_hand(cvae, passes - 1))) > 1e-3  # each pass changes the inputs
    grad = jax.grad(lambda c: elbo_terms(c, x, key=key, rollout_passes=1)[0])(cvae)
    grad_by_hand = jax.grad(lambda c: by_hand(c, 1))(cvae)
    for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(grad_by_hand)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    # half the steps predicted: between the data (mix 0) and all predicted (mix 1)
    mixed = [float(elbo_terms(cvae, x, key=jax.random.fold_in(key, i), rollout_passes=1, rollout_mix=0.5)[0])
             for i in range(4)]  # fmt: skip
    assert len(set(mixed)) == 4
    with pytest.raises(ValueError, match="rollout_mix must be in"):
        TrainConfig(rollout_mix=1.5)
    with pytest.raises(ValueError, match="rollout_passes must be >= 0"):
        TrainConfig(rollout_passes=-1)


def test_greedy_decoding_reproduces_teacher_forcing_on_its_own_output(trajectories):
    model = gj.model.init_model(tiny_config(3), space="ee", robot="panda", key=jax.random.key(1))
    x = jnp.asarray(trajectories.ee[0])
    z = model.cvae.posterior(x)[0]
    path = greedy_decode(model.cvae, x[0], x[-1], z, x.shape[0])
    assert path.shape == x.shape
    np.testing.assert_array_equal(path[0], x[0])
    np.testing.assert_array_equal(path[-1], x[-1])
    mean, _ = model.cvae.teacher_forced(path, z)
    np.testing.assert_allclose(mean, path[1:-1], atol=1e-5)


@pytest.mark.parametrize("schedule", ["constant", "cosine"])
def test_resume_after_interruption_gives_identical_parameters(tmp_path, trajectories, schedule):
    cfg = TrainConfig(steps=40, eval_every=20, lr_schedule=schedule, **FAST)
    split = (None, 4, 4)
    whole = train(trajectories, space="ee", model_config=tiny_config(3), train_config=cfg, out=tmp_path / "a",
                  split=split)  # fmt: skip

    def stop(record):
        if record["step"] == 20:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(trajectories, space="ee", model_config=tiny_config(3), train_config=cfg, out=tmp_path / "b",
              split=split, on_eval=stop)  # fmt: skip
    resumed = train(trajectories, space="ee", model_config=tiny_config(3), train_config=cfg, out=tmp_path / "b",
                    split=split)  # fmt: skip
    assert eqx.tree_equal(whole, resumed)
    steps = [json.loads(line)["step"] for line in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert steps == [20, 40]
    a = load_model(tmp_path / "a" / "best.gjm")
    assert eqx.tree_equal(a, whole)
    # A checkpoint of other settings is never mixed in.
    other = TrainConfig(steps=60, eval_every=20, lr_schedule=schedule, **{**FAST, "learning_rate": 1e-3})
    with pytest.raises(ValueError, match="other settings"):
        train(trajectories, space="ee", model_config=tiny_config(3), train_config=other, out=tmp_path / "b",
              split=split)  # fmt: skip


def test_checkpoint_of_an_older_format_is_refused_clearly(tmp_path, trajectories):
    from guided_jax.model.io import ModelFormatError, write_pytree

    # a checkpoint as written before the flat parameter vector: no "format" in its header
    write_pytree(tmp_path / "last.ckpt", {"kind": "checkpoint", "step": 10}, {"unused": jnp.zeros(2)})
    with pytest.raises(ModelFormatError, match="format 1 .* resumes format 2"):
        train(trajectories, space="ee", model_config=tiny_config(3), train_config=TrainConfig(steps=20, **FAST),
              out=tmp_path, split=(None, 4, 4))  # fmt: skip


def test_parameter_vector_round_trips_the_cvae(trajectories):
    model = gj.model.init_model(tiny_config(3), space="ee", robot="panda", key=jax.random.key(0))
    vector = ParameterVector(model.cvae)
    flat = vector.flatten(model.cvae)
    assert flat.shape == (vector.size,) and vector.size == sum(a.size for a in jax.tree.leaves(model.cvae))
    assert eqx.tree_equal(vector.module(flat), model.cvae)
    assert float(vector.flatten(vector.module(flat + 1.0)).sum()) == pytest.approx(float(flat.sum()) + vector.size)


def _flat_step_problem(trajectories, fused: bool):
    x = jnp.asarray(trajectories.ee[:8])
    model = gj.model.init_model(tiny_config(3), space="ee", robot="panda", normalizer=gj.model.Normalizer.fit(x),
                                key=jax.random.key(0))  # fmt: skip
    cfg = TrainConfig(fused_attention=fused, **FAST).resolved("ee")
    return x, model, cfg


@pytest.mark.parametrize("fused", [False, True])
def test_training_step_traces_the_fused_attention_only_when_asked(trajectories, fused):
    from guided_jax.model import attention

    x, model, cfg = _flat_step_problem(trajectories, fused)
    optimizer, step_fn, vector = make_train_step(cfg, x, model)
    params = vector.flatten(model.cvae)
    jaxpr = str(jax.make_jaxpr(step_fn)(params, optimizer.init(params), init_multipliers(), jnp.asarray(0)))
    assert ("pallas_call" in jaxpr) == fused
    assert attention.FUSED_KERNEL is False  # restored after tracing


def test_flat_training_step_equals_a_per_array_step(trajectories):
    """The library's step (one flat parameter vector) against the plain per-array optimisation
    it replaced, from the same batch and noise (the fused attention's own equality with the plain
    form: tests/test_model.py)."""
    x, model, cfg = _flat_step_problem(trajectories, False)
    optimizer, step_fn, vector = make_train_step(cfg, x, model)
    lam = init_multipliers()
    params, state = vector.flatten(model.cvae), optimizer.init(vector.flatten(model.cvae))
    for step in range(2):
        params, state, lam_out, metrics = step_fn(params, state, lam, jnp.asarray(step))

    data_key, noise_key = jax.random.split(jax.random.key(cfg.seed))
    c, cvae = model.config, model.cvae
    per_array = optax.radam(cfg.learning_rate, b1=cfg.betas[0], b2=cfg.betas[1])
    ref_state = per_array.init(eqx.filter(cvae, eqx.is_array))

    @eqx.filter_jit
    def per_array_step(cvae, ref_state, step):
        batch = model.normalizer.encode(x[loop._batch_indices(data_key, step, x.shape[0], cfg.batch_size)])
        keys = jax.random.split(jax.random.fold_in(noise_key, step), batch.shape[0])

        def loss(cvae):
            rec, kl = jax.vmap(lambda xi, ki: elbo_terms(cvae, xi, key=ki))(batch, keys)
            return rec.mean() * (x.shape[1] - 2) * c.data_dim + kl.mean() * c.num_latents * c.latent_dim

        ref_loss, grads = eqx.filter_value_and_grad(loss)(cvae)
        updates, ref_state = per_array.update(grads, ref_state, eqx.filter(cvae, eqx.is_array))
        return eqx.apply_updates(cvae, updates), ref_state, ref_loss

    for step in range(2):
        cvae, ref_state, ref_loss = per_array_step(cvae, ref_state, jnp.asarray(step))
    np.testing.assert_allclose(float(metrics["loss"]), float(ref_loss), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(vector.module(params)), jax.tree.leaves(cvae), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_cosine_schedule_decays_to_its_final_fraction_and_pins_the_steps(tmp_path, trajectories):
    cfg = TrainConfig(steps=40, eval_every=20, learning_rate=1e-3, lr_schedule="cosine", lr_final_fraction=0.1,
                      **{k: v for k, v in FAST.items() if k != "learning_rate"})  # fmt: skip
    rate = learning_rate(cfg)
    values = np.array([float(rate(s)) for s in range(41)])
    np.testing.assert_allclose(values[[0, 20, 40]], [1e-3, 0.55e-3, 1e-4], rtol=1e-5)
    assert np.all(np.diff(values) < 0)
    assert learning_rate(TrainConfig(learning_rate=2e-4)) == 2e-4
    train(trajectories, space="ee", model_config=tiny_config(3), train_config=dataclasses.replace(cfg, steps=20),
          out=tmp_path / "a", split=(None, 4, 4))  # fmt: skip
    # With a schedule, the total steps shape every step's size: a checkpoint is not resumed under others.
    with pytest.raises(ValueError, match="other settings"):
        train(trajectories, space="ee", model_config=tiny_config(3), train_config=cfg, out=tmp_path / "a",
              split=(None, 4, 4))  # fmt: skip
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="linear")


def test_log_holds_the_metrics(tmp_path, trajectories):
    cfg = TrainConfig(steps=10, eval_every=5, mixup=True, **FAST)
    train(trajectories, space="joint", model_config=tiny_config(7), train_config=cfg, out=tmp_path / "j",
          split=(None, 4, 4))  # fmt: skip
    records = [json.loads(line) for line in (tmp_path / "j" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [5, 10]
    for key in ("rec", "kl", "lambda_rec", "lambda_kl", "val_nll", "recon_err_last", "recon_err_mean"):
        assert all(math.isfinite(r[key]) for r in records), key
    with pytest.raises(ValueError, match="data have 7 dimensions"):
        train(trajectories, space="joint", model_config=tiny_config(3), train_config=cfg, out=tmp_path / "k",
              split=(None, 4, 4))  # fmt: skip


def test_best_model_is_the_lowest_checkpoint_metric_of_the_log(tmp_path, trajectories):
    # At this learning rate the validation NLL falls at every evaluation while the reconstruction
    # error is lowest at the first: the two metrics must pick different steps.
    picked = {}
    for metric in ("val_nll", "recon_err_mean"):
        cfg = TrainConfig(steps=16, eval_every=2, checkpoint_metric=metric, **{**FAST, "learning_rate": 1e-2})
        train(trajectories, space="ee", model_config=tiny_config(3), train_config=cfg, out=tmp_path / metric,
              split=(None, 4, 4))  # fmt: skip
        records = [json.loads(line) for line in (tmp_path / metric / "log.jsonl").read_text().splitlines()]
        best = min(records, key=lambda r: r[metric])  # the first of equal values, as the loop keeps it
        extra = read_header(tmp_path / metric / "best.gjm")["extra"]
        assert extra["step"] == best["step"] and extra[metric] == best[metric]
        picked[metric] = best["step"]
    assert picked["val_nll"] != picked["recon_err_mean"], picked
    with pytest.raises(ValueError, match="checkpoint_metric must be one of"):
        TrainConfig(checkpoint_metric="val_rec")


def test_cli_train(tmp_path, trajectories):
    data = trajectories.save(tmp_path / "d.npz")
    out = tmp_path / "run"
    args = ["train", "--data", str(data), "--space", "ee", "--config", "tiny", "--out", str(out), "--steps", "6",
            "--batch-size", "4", "--eval-every", "3", "--train-size", "16", "--val-size", "4", "--test-size", "4",
            "--nll-beta", "0.5", "--rollout-passes", "1", "--quiet"]  # fmt: skip
    assert main(args) == 0
    train_config = read_header(out / "best.gjm")["extra"]["train_config"]
    assert train_config["nll_beta"] == 0.5 and train_config["rollout_passes"] == 1
    model = load_model(out / "best.gjm")
    assert model.space == "ee" and model.robot == "panda"
