"""The CVAE: attention against a reference, masks and causality, encoder symmetry, file format."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from guided_jax.model import (
    ModelConfig,
    ModelFormatError,
    Normalizer,
    attention,
    init_model,
    load_model,
    paper_config,
    save_model,
    tiny_config,
)
from guided_jax.model.attention import CPU_CAUSAL_BLOCK, attend, causal_attend, reference_attention


@pytest.fixture(scope="module")
def model():
    return init_model(tiny_config(3), space="ee", robot="panda", key=jax.random.key(0))


@pytest.mark.parametrize("heads,dh,n,s", [(8, 2, 7, 7), (2, 8, 5, 3), (1, 4, 1, 6)])
def test_fused_attention_matches_reference(heads, dh, n, s):
    kq, kk, kv, km = jax.random.split(jax.random.key(heads * 100 + n), 4)
    q = jax.random.normal(kq, (n, heads, dh))
    k, v = jax.random.normal(kk, (s, heads, dh)), jax.random.normal(kv, (s, heads, dh))
    mask = jax.random.bernoulli(km, 0.7, (n, s)).at[:, 0].set(True)  # every query sees something
    for m in (None, mask):
        np.testing.assert_allclose(attend(q, k, v, m), reference_attention(q, k, v, m), rtol=1e-5, atol=1e-6)


def _attention_gradients(fn, q, k, v, w):
    return jax.grad(lambda q, k, v: (fn(q, k, v) * w).sum(), argnums=(0, 1, 2))(q, k, v)


@pytest.mark.parametrize("manual", [True, False])
@pytest.mark.parametrize("heads,dh,n,s", [(8, 2, 7, 7), (2, 8, 5, 3)])
def test_attention_backward_matches_autodiff_of_reference(heads, dh, n, s, manual, monkeypatch):
    """attend's gradients (hand-written backward, or autodiff of the plain forward) equal
    autodiff through the per-head reference."""
    monkeypatch.setattr(attention, "MANUAL_BACKWARD", manual)
    kq, kk, kv, km, kw = jax.random.split(jax.random.key(heads + n), 5)
    q = jax.random.normal(kq, (n, heads, dh))
    k, v = jax.random.normal(kk, (s, heads, dh)), jax.random.normal(kv, (s, heads, dh))
    w = jax.random.normal(kw, (n, heads, dh))
    mask = jax.random.bernoulli(km, 0.7, (n, s)).at[:, 0].set(True)
    for m in (None, mask):
        ours = _attention_gradients(lambda q, k, v, m=m: attend(q, k, v, m), q, k, v, w)
        reference = _attention_gradients(lambda q, k, v, m=m: reference_attention(q, k, v, m), q, k, v, w)
        for a, b in zip(ours, reference, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("heads,dh,n,s,kind", [(8, 2, 63, 63, "causal"), (8, 2, 20, 33, "mask"), (2, 4, 5, 3, "none")])
def test_pallas_attention_kernel_equals_plain_attention(heads, dh, n, s, kind):
    """The fused Pallas kernels (interpreted here) against the plain masked form under autodiff:
    values and gradients, a fully masked query row included, and vmapped against a loop."""
    from guided_jax.model.fused_attention import fused_attend

    kq, kk, kv, km, kw = jax.random.split(jax.random.key(n + s), 5)
    q, w = jax.random.normal(kq, (n, heads, dh)), jax.random.normal(kw, (n, heads, dh))
    k, v = jax.random.normal(kk, (s, heads, dh)), jax.random.normal(kv, (s, heads, dh))
    mask = {"causal": jnp.tril(jnp.ones((n, s), dtype=bool)), "none": None,
            "mask": jax.random.bernoulli(km, 0.6, (n, s)).at[3].set(False)}[kind]  # fmt: skip
    causal = kind == "causal"

    def fused(q, k, v):
        return fused_attend(q, k, v, None if causal else mask, causal=causal, interpret=True)

    def plain(q, k, v):
        return attention._attend_plain(q, k, v, mask)

    np.testing.assert_allclose(fused(q, k, v), plain(q, k, v), rtol=1e-5, atol=1e-6)
    for a, b in zip(_attention_gradients(fused, q, k, v, w), _attention_gradients(plain, q, k, v, w), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    batch = jnp.stack([q, 0.5 * q, -q])
    np.testing.assert_allclose(jax.vmap(fused, in_axes=(0, None, None))(batch, k, v),
                               jnp.stack([plain(x, k, v) for x in batch]), rtol=1e-5, atol=1e-6)  # fmt: skip


def test_pallas_attention_kernel_serves_the_model(model, monkeypatch):
    """With FUSED_KERNEL on, the whole CVAE's loss and gradients equal those of the plain form."""
    from guided_jax.train.losses import elbo_terms

    x = jax.random.normal(jax.random.key(5), (2, 8, 3))

    def loss(cvae):
        rec, kl = jax.vmap(lambda xi: elbo_terms(cvae, xi, key=jax.random.key(1)))(x)
        return (rec + kl).sum()

    monkeypatch.setattr(attention, "FUSED_KERNEL", False)
    plain_loss, plain_grad = eqx.filter_value_and_grad(loss)(model.cvae)
    monkeypatch.setattr(attention, "FUSED_KERNEL", True)
    fused_loss, fused_grad = eqx.filter_value_and_grad(loss)(model.cvae)
    np.testing.assert_allclose(fused_loss, plain_loss, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(fused_grad), jax.tree.leaves(plain_grad), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("n", [1, CPU_CAUSAL_BLOCK - 3, CPU_CAUSAL_BLOCK, 2 * CPU_CAUSAL_BLOCK + 5])
def test_blocked_causal_attention_equals_masked_attention(n, monkeypatch):
    """causal_attend (query blocks, keys up to each block's end) equals attend with the causal
    mask, values and gradients, also when n is not a multiple of the block."""
    monkeypatch.setattr(attention, "CAUSAL_BLOCK", CPU_CAUSAL_BLOCK)
    kq, kk, kv, kw = jax.random.split(jax.random.key(n), 4)
    q, k, v, w = (jax.random.normal(key, (n, 8, 2)) for key in (kq, kk, kv, kw))
    causal = jnp.tril(jnp.ones((n, n), dtype=bool))
    np.testing.assert_allclose(causal_attend(q, k, v), attend(q, k, v, causal), rtol=1e-5, atol=1e-6)
    ours = _attention_gradients(causal_attend, q, k, v, w)
    masked = _attention_gradients(lambda q, k, v: attend(q, k, v, causal), q, k, v, w)
    for a, b in zip(ours, masked, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_shapes_of_every_part(model):
    cfg = model.config
    x = jax.random.normal(jax.random.key(1), (20, 3))
    mean, std = model.cvae.posterior(x)
    assert mean.shape == std.shape == (cfg.num_latents, cfg.latent_dim) and (std > 0).all()
    pm, ps = model.cvae.prior(x[0], x[-1], 20)
    assert pm.shape == ps.shape == mean.shape
    tm, ts = model.cvae.teacher_forced(x, mean)
    assert tm.shape == ts.shape == (18, 3) and (ts >= cfg.min_std).all()
    paper = init_model(paper_config(7), space="joint", robot="iiwa", key=jax.random.key(2))
    assert len(paper.cvae.decoder.layers) == 10 and paper.cvae.decoder.layers[0].self_attention.attention.heads == 8


@pytest.mark.parametrize("variant", [{}, {"norm": "pre"}, {"velocity_tokens": True, "goal_offset_tokens": True}])
def test_decoder_is_causal(variant):
    """Changing a future token never changes an earlier prediction (every block variant)."""
    model = init_model(dataclasses.replace(tiny_config(3), **variant), space="ee", robot="panda", key=jax.random.key(0))
    dec, z = model.cvae.decoder, jnp.ones((2, 4))
    tokens = jax.random.normal(jax.random.key(3), (12, 3))
    times = jnp.concatenate([jnp.array([11]), jnp.arange(11)])
    mean, std = dec(tokens, times, z)
    for p in (3, 7, 11):
        changed = tokens.at[p].add(5.0)
        mean2, std2 = dec(changed, times, z)
        np.testing.assert_array_equal(mean2[:p], mean[:p])
        np.testing.assert_array_equal(std2[:p], std[:p])
        assert not np.allclose(mean2[p], mean[p])


def test_encoder_is_a_function_of_the_set_of_timed_samples(model):
    """PerceiverIO reads (sample, time) pairs as a set: permuting pairs changes nothing, while
    the time embedding makes the order of samples in time matter."""
    enc = model.cvae.posterior_net
    enc = eqx.tree_at(lambda e: e.embed.positions, enc, jax.random.normal(jax.random.key(8), (64, 16)))
    x = jax.random.normal(jax.random.key(4), (16, 3))
    times = jnp.arange(16)
    perm = jax.random.permutation(jax.random.key(5), 16)
    np.testing.assert_allclose(enc(x[perm], times[perm])[0], enc(x, times)[0], rtol=1e-5, atol=1e-6)
    assert not np.allclose(enc(x[perm], times)[0], enc(x, times)[0], atol=1e-4)


def test_encoder_padding_mask_hides_padded_samples(model):
    x = jax.random.normal(jax.random.key(6), (10, 3))
    valid = jnp.arange(10) < 6
    garbage = x.at[6:].set(1e3)
    np.testing.assert_allclose(model.cvae.posterior(garbage, valid)[0], model.cvae.posterior(x, valid)[0], atol=1e-6)


def test_prior_depends_on_endpoints_and_horizon(model):
    a, b = jnp.zeros(3), jnp.ones(3)
    base = model.cvae.prior(a, b, 64)[0]
    assert not np.allclose(model.cvae.prior(a, b, 32)[0], base)
    assert not np.allclose(model.cvae.prior(b, a, 64)[0], base)


def test_vmap_over_a_batch_equals_a_loop(model):
    x = jax.random.normal(jax.random.key(7), (4, 12, 3))
    batched = jax.vmap(model.cvae.posterior)(x)[0]
    for i in range(4):
        np.testing.assert_allclose(batched[i], model.cvae.posterior(x[i])[0], rtol=1e-5, atol=1e-6)


def test_save_load_round_trip(tmp_path, model):
    norm = Normalizer.fit(np.random.default_rng(0).normal(size=(5, 8, 3)) * 3 + 1)
    trained = eqx.tree_at(lambda m: m.normalizer, model, norm)
    path = save_model(tmp_path / "m.gjm", trained, extra={"note": "test"})
    back = load_model(path)
    assert eqx.tree_equal(back, trained)
    assert back.config == trained.config and back.space == "ee" and back.robot == "panda"


def test_damaged_or_mismatched_files_raise(tmp_path, model):
    path = save_model(tmp_path / "m.gjm", model)
    raw = path.read_bytes()
    (tmp_path / "cut.gjm").write_bytes(raw[:-10])
    with pytest.raises(ModelFormatError, match="checksum"):
        load_model(tmp_path / "cut.gjm")
    (tmp_path / "other.gjm").write_bytes(b"PK\x03\x04" + raw[4:])
    with pytest.raises(ModelFormatError, match="not a guided_jax model"):
        load_model(tmp_path / "other.gjm")
    header_at = raw.index(b'"embed_dim": 16')
    (tmp_path / "wrong.gjm").write_bytes(raw[:header_at] + b'"embed_dim": 32' + raw[header_at + 15 :])
    with pytest.raises(ModelFormatError, match="does not match"):
        load_model(tmp_path / "wrong.gjm")


def test_named_configs():
    from guided_jax.model import named_config

    assert named_config("paper", 7) == paper_config(7)
    kinematic = named_config("kinematic", 3)
    assert kinematic.velocity_tokens and kinematic.goal_offset_tokens and kinematic.decoder_layers == 10
    assert named_config("wide", 3).decoder_heads == 2
    with pytest.raises(ValueError, match="config must be one of paper, wide, kinematic, compact, tiny"):
        named_config("huge", 3)


def test_config_validation():
    with pytest.raises(ValueError, match="divisible by decoder_heads"):
        ModelConfig(embed_dim=16, decoder_heads=3)
    with pytest.raises(ValueError, match="num_latents must be a positive integer"):
        ModelConfig(num_latents=0)
    with pytest.raises(ValueError, match="norm must be 'post' or 'pre'"):
        ModelConfig(norm="mid")
    with pytest.raises(ValueError, match="unknown model config keys"):
        ModelConfig.from_dict({"embed_dims": 3})
