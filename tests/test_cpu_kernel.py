"""The compiled CPU beam step (``decode/cpu_kernel``) equals the XLA beam step it replaces."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import beam_decoding_problem

import guided_jax as gj
from guided_jax.decode import beam as beam_module
from guided_jax.decode import cache as cache_module
from guided_jax.decode import cpu_kernel
from guided_jax.decode import truncated as truncated_module
from guided_jax.decode.cache import decode_beams, init_beams, select_beams, tile_beams
from guided_jax.decode.constraints import SEARCH_MARGIN, Spheres
from guided_jax.model import init_model, tiny_config

pytestmark = pytest.mark.skipif(not cpu_kernel.available(), reason="no C++ compiler for the CPU kernel")

# head sizes 8 and 16 (the vectorised attention: two heads or one per AVX-512 register), 4 and 2
# (the generic one); one and two latents; both norms; the shipped width 64 (4 heads of 16)
VARIANTS = [
    dict(velocity_tokens=True),
    dict(num_latents=1, norm="pre", goal_offset_tokens=True),
    dict(num_latents=1, decoder_heads=4, velocity_tokens=True, goal_offset_tokens=True),
    dict(embed_dim=32, decoder_heads=4, num_latents=1, decoder_layers=3, velocity_tokens=True),
    dict(embed_dim=32, decoder_heads=2, velocity_tokens=True),
    dict(embed_dim=64, decoder_heads=4, num_latents=1, decoder_layers=2, velocity_tokens=True, goal_offset_tokens=True),
    dict(decoder_heads=8),
]


@pytest.mark.parametrize("variant", VARIANTS)
def test_kernel_beam_steps_equal_the_xla_beam_steps(variant, monkeypatch):
    """Beams continued from shuffled parents, step by step to the cache's last position: the
    kernel's predictive equals the XLA ancestry layout's, and so does the ancestor table."""
    _compare_beam_steps(dataclasses.replace(tiny_config(3), **variant), 5, monkeypatch)


@pytest.mark.parametrize(
    "width, beams", [(32, 2), (32, 3), (32, 6), (32, 7), (32, 13), (64, 5), (64, 6), (64, 16), (64, 25)]
)
def test_kernel_beam_steps_equal_the_xla_beam_steps_at_every_row_block(width, beams, monkeypatch):
    """The dense products' row blocks of 2 to 6 rows (13 beams: 5 + 4 + 4; 7: 4 + 3), or (width
    64, where the CPU has AMX) on tiles 16 rows at a time (6; 16; 25: 16 + 9; 5 beams: too few for
    tiles), each equal the XLA step."""
    config = dataclasses.replace(tiny_config(3), embed_dim=width, decoder_heads=4, num_latents=1, velocity_tokens=True)
    _compare_beam_steps(config, beams, monkeypatch)


def _compare_beam_steps(config, beams: int, monkeypatch):
    horizon = 12
    decoder, cache, tokens, parents = beam_decoding_problem(config, horizon, beams, seed=0)
    monkeypatch.setattr(cache_module, "CPU_KERNEL", False)
    monkeypatch.setattr(cache_module, "ANCESTRY_CACHE", True)
    xla = tile_beams(cache, beams, decoder)
    monkeypatch.setattr(cache_module, "CPU_KERNEL", True)
    kernel = tile_beams(cache, beams, decoder)
    assert xla.weights is None and kernel.weights is not None
    step = jax.jit(decode_beams)
    for j in range(horizon - 2):  # positions 2 .. horizon - 1: the cache's last
        xla, mean, std = step(decoder, xla, tokens[j], parents[j])
        kernel, kernel_mean, kernel_std = step(decoder, kernel, tokens[j], parents[j])
        np.testing.assert_allclose(kernel_mean, mean, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(kernel_std, std, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(kernel.ancestors, xla.ancestors)
    assert int(kernel.length) == horizon
    moved = select_beams(kernel, jnp.arange(beams)[::-1])
    np.testing.assert_array_equal(moved.ancestors, kernel.ancestors[::-1])


@pytest.mark.parametrize("variant", [VARIANTS[0], VARIANTS[1], VARIANTS[5]])
def test_prefix_call_equals_the_xla_prefix_and_leaves_only_unread_rows(variant, monkeypatch):
    """``init_beams`` by one call (goal and start decoded for beam 0) gives the XLA prefix's
    predictive and rows, and the steps after it never read the rows it leaves unwritten: with
    every other row of the cache NaN, they equal the XLA steps."""
    config, beams, horizon = dataclasses.replace(tiny_config(3), **variant), 5, 10
    decoder, _, tokens, parents = beam_decoding_problem(config, horizon, beams, seed=2)
    z = jax.random.normal(jax.random.key(3), (config.num_latents, config.latent_dim))
    start, goal = jnp.array([0.1, -0.3, 0.2]), jnp.array([0.9, 0.4, -0.5])
    monkeypatch.setattr(cache_module, "ANCESTRY_CACHE", True)
    monkeypatch.setattr(cache_module, "CPU_KERNEL", False)
    xla, mean, std = init_beams(decoder, z, start, goal, horizon, horizon, beams)
    monkeypatch.setattr(cache_module, "CPU_KERNEL", True)
    kernel, kernel_mean, kernel_std = jax.jit(init_beams, static_argnums=(4, 5, 6))(
        decoder, z, start, goal, horizon, horizon, beams
    )
    np.testing.assert_allclose(kernel_mean, mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(kernel_std, std, rtol=1e-5, atol=1e-6)
    kv = kernel.keys[0]  # (S, L, 2, B, D)
    reference = cache_module._kernel_layout(cache_module.init_cache(decoder, z, start, goal, horizon, horizon)[0],
                                            beams, decoder)  # fmt: skip
    np.testing.assert_allclose(kv[:2, :, :, 0], reference.keys[0][:2, :, :, 0], rtol=1e-5, atol=1e-5)
    poisoned = jnp.full_like(kv, jnp.nan).at[:2, :, :, 0].set(kv[:2, :, :, 0])
    kernel = kernel._replace(keys=(poisoned,))
    assert int(kernel.length) == 2 and (kernel.ancestors == 0).all()
    step = jax.jit(decode_beams)
    for j in range(horizon - 2):
        xla, mean, std = step(decoder, xla, tokens[j], parents[j])
        kernel, kernel_mean, kernel_std = step(decoder, kernel, tokens[j], parents[j])
        np.testing.assert_allclose(kernel_mean, mean, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(kernel_std, std, rtol=1e-5, atol=1e-6)


def _tiny_decoder(embed_dim: int, seed: int):
    from guided_jax.model.attention import input_major

    config = dataclasses.replace(tiny_config(3), embed_dim=embed_dim, decoder_heads=4, num_latents=1, decoder_layers=2)
    return input_major(init_model(config, space="ee", robot="panda", key=jax.random.key(seed)).cvae.decoder)


@pytest.mark.skipif(not cpu_kernel.tiles_available(), reason="no AMX tiles on this CPU")
def test_tile_blocks_hold_each_products_bfloat16_parts(monkeypatch):
    """With tiles, the packed weights are the float32 ones, padded to 16 floats, then each
    product's blocks: its bfloat16 high part (rounded to nearest even) and the remainder's, in
    amx_dense.h's layout (unpacked here by numpy); vmapped over two decoders, each's own."""
    decoder = _tiny_decoder(64, seed=0)
    monkeypatch.setattr(cpu_kernel, "TILES", False)
    plain = np.asarray(cpu_kernel.pack_decoder(decoder))
    monkeypatch.setattr(cpu_kernel, "TILES", None)
    packed = np.asarray(cpu_kernel.pack_decoder(decoder))
    start = -(-plain.size // 16) * 16
    np.testing.assert_array_equal(packed[: plain.size], plain)
    np.testing.assert_array_equal(packed[plain.size : start], 0.0)
    products = [decoder.embed.linear.weight]
    for layer in decoder.layers:
        sa, ca, mlp = layer.self_attention.attention, layer.cross_attention.attention, layer.mlp
        products += [sa.query.weight, sa.key_value.weight, sa.out.weight, ca.query.weight, ca.out.weight]
        products += [mlp.hidden.weight, mlp.out.weight]
    products += [decoder.head.hidden.weight, decoder.head.out.weight]
    tiled = [np.asarray(w) for w in products if w.shape[0] % 32 == 0 and w.shape[1] % 16 == 0]
    assert len(tiled) == 2 * 7 + 1  # embed (9 features) and the head's output (6) have none
    halves = packed[start:].view(np.uint16)
    at = 0
    for w in tiled:
        inp, out = w.shape
        blocks = halves[at : at + 2 * w.size].reshape(inp // 32, out // 16, 2, 16, 16, 2)  # kb, nb, part, kk, n, e
        at += 2 * w.size
        parts = blocks.transpose(2, 0, 3, 5, 1, 4).reshape(2, inp, out)  # part, (kb kk e), (nb n)
        high, low = (np.left_shift(p.astype(np.uint32), 16).view(np.float32) for p in parts)
        np.testing.assert_array_equal(high, np.asarray(jnp.asarray(w).astype(jnp.bfloat16).astype(jnp.float32)))
        np.testing.assert_array_equal(low, np.asarray(jnp.asarray(w - high).astype(jnp.bfloat16).astype(jnp.float32)))
        assert np.abs(low).max() > 0 and np.abs(high + low - w).max() <= 2.0**-16 * np.abs(w).max()
    assert at == halves.size
    other = _tiny_decoder(64, seed=1)
    both = jax.tree.map(lambda *a: jnp.stack(a), decoder, other)
    stacked = np.asarray(jax.vmap(cpu_kernel.pack_decoder)(both))
    np.testing.assert_array_equal(stacked[0], packed)
    np.testing.assert_array_equal(stacked[1], np.asarray(cpu_kernel.pack_decoder(other)))


def test_packed_weights_are_kept_per_decoder_and_generate_uses_its_own(monkeypatch):
    """``packed_weights`` packs a concrete decoder once (the same array while that decoder
    lives, dropped with it; None under a trace), and generate() with two models alternating
    (their weights packed outside the program) equals generate traced with each model, which
    packs in the program."""
    import gc

    monkeypatch.setattr(cache_module, "CPU_KERNEL", True)
    model, start, goal, items = _problem()
    other = eqx.tree_at(
        lambda m: m.cvae, model, init_model(model.config, space="ee", robot="panda", key=jax.random.key(9)).cvae
    )
    first = cpu_kernel.packed_weights(model.cvae.decoder)
    np.testing.assert_array_equal(first, cpu_kernel.pack_decoder(model.cvae.decoder))
    assert cpu_kernel.packed_weights(other.cvae.decoder) is not first
    assert cpu_kernel.packed_weights(model.cvae.decoder) is first
    seen = []
    jax.jit(lambda d: seen.append(cpu_kernel.packed_weights(d)) or 0)(model.cvae.decoder)
    assert seen == [None]
    cons = gj.Constraints.combine(3, items)
    run = lambda m: gj.generate(m, start, goal, cons, key=jax.random.key(5), beam_size=4, horizon=12).trajectory  # noqa: E731
    traced = jax.jit(run)
    for m in (model, other, model):  # float rounding apart (the traced call fuses differently)
        np.testing.assert_allclose(run(m), traced(m), rtol=1e-5, atol=1e-6)
    assert np.abs(run(model) - run(other)).max() > 1e-3
    gone = cpu_kernel.packed_weights(_tiny_decoder(32, seed=3))
    assert gone is not None
    gc.collect()
    assert all(kept[0]() is not None for kept in cpu_kernel._packed.entries.values())


def test_tiles_switched_on_where_unavailable_is_an_error(monkeypatch):
    monkeypatch.setattr(cpu_kernel, "tiles_available", lambda: False)
    monkeypatch.setattr(cpu_kernel, "TILES", None)
    assert not cpu_kernel.tiles_on()
    monkeypatch.setattr(cpu_kernel, "TILES", True)
    with pytest.raises(RuntimeError, match="TILES is True"):
        cpu_kernel.tiles_on()


def _problem():
    config = dataclasses.replace(tiny_config(3), velocity_tokens=True, goal_offset_tokens=True)
    model = init_model(config, space="ee", robot="panda", key=jax.random.key(4))
    start, goal = jnp.array([0.3, -0.2, 0.5]), jnp.array([0.5, 0.3, 0.4])
    items = [gj.SphereObstacles(jnp.array([[0.4, 0.05, 0.45]]), jnp.array([0.05])),
             gj.VelocityBounds(jnp.full(3, -0.05), jnp.full(3, 0.05))]  # fmt: skip
    return model, start, goal, items


@pytest.mark.parametrize(("search", "via"), [("beam", None), ("beam", "gaussian"), ("cbs", "bridge")])
def test_kernel_generates_the_xla_trajectories(search, via, monkeypatch):
    """``generate`` with beams through the kernel (its prefix, the obstacle penalty, top-k, normal
    quantile and the whole selection through their calls) equals the XLA beam search (float32
    rounding), with spheres and velocity bounds, and a via point of either method."""
    model, start, goal, items = _problem()
    # a second sphere near the path this model takes without spheres
    items[0] = gj.SphereObstacles(jnp.array([[0.4, 0.05, 0.45], [0.26, -0.12, 0.32]]), jnp.array([0.05, 0.04]))
    if via:
        items.append(gj.ViaPoint(8, 0.5 * (start + goal), 0.01, method=via))
    cons = gj.Constraints.combine(3, items)

    def run():
        return generate(model, start, goal, cons, key=jax.random.key(5), beam_size=4, search=search, horizon=16)

    generate = gj.generate
    results = []
    for on in (False, True):  # the decoder step and the obstacle penalty as XLA ops, then as calls
        monkeypatch.setattr(cache_module, "CPU_KERNEL", on)
        monkeypatch.setattr(beam_module, "CPU_PENALTY", on)
        monkeypatch.setattr(beam_module, "CPU_TOP_K", on)
        monkeypatch.setattr(beam_module, "CPU_SELECT", on)
        monkeypatch.setattr(truncated_module, "CPU_NDTRI", on)
        jax.clear_caches()  # the layout is read when the program is traced
        results.append(run())
    jax.clear_caches()
    for a, b in zip(jax.tree.leaves(results[0]), jax.tree.leaves(results[1]), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-4, atol=1e-5)


def test_vmapped_kernel_equals_single_calls(monkeypatch):
    """Under vmap the kernel loops over the batch (broadcasting unbatched inputs): vmapped over
    goals, over keys only (one shared cache) and nested, it equals one call per problem (to the
    float rounding that vmap changes in the XLA scoring ops around it)."""
    monkeypatch.setattr(cache_module, "CPU_KERNEL", True)
    jax.clear_caches()
    model, start, goal, items = _problem()
    cons = gj.Constraints.combine(3, items)
    one = lambda k, g: gj.generate(model, start, g, cons, key=k, beam_size=3, horizon=12).trajectory  # noqa: E731
    keys = jax.random.split(jax.random.key(6), 4)
    goals = goal + 0.05 * jax.random.normal(jax.random.key(7), (4, 3))
    single = np.stack([one(k, g) for k, g in zip(keys, goals, strict=True)])
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)  # noqa: E731
    close(jax.vmap(one)(keys, goals), single)
    same_goal = np.stack([one(k, goal) for k in keys])
    close(jax.vmap(one, in_axes=(0, None))(keys, goal), same_goal)
    nested = jax.vmap(jax.vmap(one))(keys.reshape(2, 2), goals.reshape(2, 2, 3))
    close(nested.reshape(single.shape), single)
    jax.clear_caches()


def test_unavailable_kernel_falls_back_with_a_warning(monkeypatch, tmp_path):
    """No compiler, or a source that does not compile: a warning, and decoding stays in XLA."""
    monkeypatch.setattr(cpu_kernel, "_compiler", lambda: None)
    with pytest.warns(UserWarning, match="no C\\+\\+ compiler"):
        assert not cpu_kernel.available.__wrapped__()
    monkeypatch.undo()
    broken = tmp_path / "beam_step.cc"
    broken.write_text("this is not C++\n")
    monkeypatch.setattr(cpu_kernel, "SOURCES", (broken,))
    monkeypatch.setenv("GUIDED_JAX_CACHE", str(tmp_path / "cache"))
    with pytest.warns(UserWarning, match="unavailable"):
        assert not cpu_kernel.available.__wrapped__()
    monkeypatch.setenv("GUIDED_JAX_CPU_KERNEL", "0")
    assert not cpu_kernel.available.__wrapped__()


def test_the_compiled_library_is_cached_by_source(monkeypatch, tmp_path):
    monkeypatch.setenv("GUIDED_JAX_CACHE", str(tmp_path))
    compiler = cpu_kernel._compiler()
    path = cpu_kernel.build(compiler)
    assert path.parent == tmp_path / "kernels" and path.exists()
    assert cpu_kernel.build(compiler) == path  # cached: no second build
    header = tmp_path / "ffi_common.h"
    header.write_text(cpu_kernel.HEADERS[0].read_text() + "\n// changed\n")
    monkeypatch.setattr(cpu_kernel, "HEADERS", (header,))
    assert cpu_kernel.library_path(compiler) != path  # a changed header: another library


def test_beams_split_over_threads_equal_one_thread(monkeypatch):
    """25 beams split over 3 threads (and 2 vmapped problems split into 3 beam ranges each) give
    the same bits as the calling thread alone: every beam's arithmetic is its own."""
    beams, horizon = 25, 8
    decoder, cache, tokens, parents = beam_decoding_problem(tiny_config(3), horizon, beams, seed=1)
    monkeypatch.setattr(cache_module, "CPU_KERNEL", True)
    tiled = tile_beams(cache, beams, decoder)
    batched = jax.tree.map(lambda a: jnp.stack([a, a]), tiled)
    runs = {}
    for threads in (1, 3):
        monkeypatch.setattr(cpu_kernel, "THREADS", threads)
        single, vmapped = jax.jit(decode_beams), jax.jit(jax.vmap(decode_beams, in_axes=(None, 0, 0, None)))
        state, states, outputs = tiled, batched, []
        for j in range(horizon - 2):
            state, mean, std = single(decoder, state, tokens[j], parents[j])
            moved = jnp.stack([tokens[j], tokens[j][::-1]])
            states, means, stds = vmapped(decoder, states, moved, parents[j])
            outputs += [mean, std, means, stds]
        runs[threads] = outputs + jax.tree.leaves(state) + jax.tree.leaves(states)
    for one, three in zip(runs[1], runs[3], strict=True):
        np.testing.assert_array_equal(one, three)


def test_searches_from_two_threads_share_lingering_helpers_safely(monkeypatch):
    """Two beam searches run at once from two Python threads, their steps split over 2 threads
    each with helpers that linger between steps (and may take the other search's steps), give
    the trajectories each gives alone."""
    import threading

    monkeypatch.setattr(cpu_kernel, "THREADS", 2)
    jax.clear_caches()
    model, start, goal, items = _problem()
    cons = gj.Constraints.combine(3, items)
    run = jax.jit(lambda k, g: gj.generate(model, start, g, cons, key=k, beam_size=25, horizon=16).trajectory)
    problems = [(jax.random.key(i), goal + 0.02 * i) for i in range(6)]
    alone = [np.asarray(run(*p)) for p in problems]
    together: dict[int, np.ndarray] = {}

    def worker(indices):
        for i in indices:
            together[i] = np.asarray(run(*problems[i]))

    threads = [threading.Thread(target=worker, args=(range(k, 6, 2),)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, expected in enumerate(alone):
        np.testing.assert_array_equal(together[i], expected)
    jax.clear_caches()


def test_kernel_updates_an_unbatched_cache_under_vmap(monkeypatch):
    """The kernel writes the new keys/values into the cache's own buffer, so under vmap an
    unbatched cache is given one per problem (nested vmaps too): each equals its own call."""
    beams, horizon = 4, 8
    decoder, cache, tokens, parents = beam_decoding_problem(tiny_config(3), horizon, beams, seed=2)
    monkeypatch.setattr(cache_module, "CPU_KERNEL", True)
    tiled = tile_beams(cache, beams, decoder)
    moved = jnp.stack([tokens[0], tokens[0][::-1], 2 * tokens[0]])  # (3, B, d)
    step = lambda t: decode_beams(decoder, tiled, t, parents[0])  # noqa: E731
    once = jax.jit(jax.vmap(step))(moved)
    twice = jax.jit(jax.vmap(jax.vmap(step)))(jnp.stack([moved, moved[::-1]]))
    for i in range(3):
        single = jax.jit(step)(moved[i])
        for a, b, c in zip(jax.tree.leaves(single), jax.tree.leaves(once), jax.tree.leaves(twice), strict=True):
            np.testing.assert_array_equal(b[i], a)
            np.testing.assert_array_equal(c[0, i], a)
            np.testing.assert_array_equal(c[1, 2 - i], a)
    np.testing.assert_array_equal(tiled.keys[0], tile_beams(cache, beams, decoder).keys[0])  # the input kept


def _spheres(key, count: int = 4):
    a, b = jax.random.split(key)
    return Spheres(center=jax.random.uniform(a, (count, 3)), radius=0.1 + 0.2 * jax.random.uniform(b, (count,)),
                   active=jnp.arange(count) != 1, weight=jnp.linspace(10.0, 40.0, count))  # fmt: skip


def test_kernel_penalty_equals_the_spheres_penalty():
    """``swept_penalty`` equals ``Spheres.penalty_major`` of the step into each candidate plus the
    step after it: an inactive sphere, per-sphere weights, steps of length 0, and vmapped over
    problems with their own spheres."""
    keys = jax.random.split(jax.random.key(8), 5)
    last = jax.random.uniform(keys[0], (3, 6, 1))
    cand = jax.random.uniform(keys[1], (3, 6, 7)).at[:, 0, 0].set(last[:, 0, 0])  # a step of length 0
    after = jax.random.uniform(keys[2], (3, 6, 7)).at[:, 1].set(cand[:, 1])
    spheres = _spheres(keys[3])
    grow = 1 + SEARCH_MARGIN

    def reference(last, cand, after, spheres):
        return spheres.penalty_major(cand, last) + spheres.penalty_major(after, cand)

    expected = reference(last, cand, after, spheres)
    assert (expected > 0).sum() > 5 and (expected == 0).sum() > 5  # inside and outside some sphere
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)  # noqa: E731
    close(cpu_kernel.swept_penalty(last, cand, after, spheres, grow), expected)
    scalar = dataclasses.replace(spheres, weight=jnp.float32(25.0))
    close(cpu_kernel.swept_penalty(last, cand, after, scalar, grow), reference(last, cand, after, scalar))
    batch = jax.tree.map(lambda *a: jnp.stack(a), spheres, _spheres(keys[4]))
    points = [jnp.stack([a, a[::-1]]) for a in (last, cand, after)]
    vmapped = jax.vmap(lambda *a: cpu_kernel.swept_penalty(*a, grow))(*points, batch)
    close(vmapped, jax.vmap(reference)(*points, batch))
    shared = jax.vmap(lambda *a: cpu_kernel.swept_penalty(*a, spheres, grow))(*points)  # spheres broadcast
    close(shared[0], expected)


@pytest.mark.parametrize("bounded, spheres, known", [(False, True, True), (True, True, True), (True, True, False),
                                                     (False, False, True), (True, False, True)])  # fmt: skip
def test_select_call_equals_the_scores_and_top_k(bounded, spheres, known, monkeypatch):
    """``beam.select_candidates`` (one call: draws where the program knows there are no bounds,
    log-densities, swept penalties, top-k, gathers) returns what ``score_predictive``, ``top_k``
    and the gathers do: the same indices, totals, candidates and log-densities, with beams near a
    sphere (widened draws), an inactive sphere, bounds that clip, the last steps (the goal), and
    the constraint kinds known to the program or not. The reference is XLA's: its penalty and
    normal quantile, not the compiled calls'."""
    from guided_jax.decode.constraints import kinds_present
    from guided_jax.decode.generate import _normalised

    monkeypatch.setattr(beam_module, "CPU_PENALTY", False)
    monkeypatch.setattr(truncated_module, "CPU_NDTRI", False)

    model, _, _, _ = _problem()
    norm, S, horizon = model.normalizer, 6, 16
    # beams moving 2 cm per step along x towards a sphere 24 cm ahead (and a goal beyond it),
    # which only the step after a candidate reaches (extrapolated 10 steps at j = 1, 7 at j = 7),
    # and an inactive sphere on them
    origin, step = norm.decode(jnp.zeros(3)), jnp.array([0.02, 0.0, 0.0])
    goal = origin + 15 * step
    items = [gj.VelocityBounds(jnp.full(3, -0.025), jnp.full(3, 0.025))] if bounded else []
    if spheres:
        items.append(gj.SphereObstacles(jnp.stack([origin + 12 * step, origin]), jnp.array([0.05, 0.1])))
    cons = gj.Constraints.combine(3, items)
    if spheres:
        cons = dataclasses.replace(cons, obstacles=dataclasses.replace(cons.obstacles, active=jnp.array([True, False])))
    cons = dataclasses.replace(cons, known=kinds_present(cons) if known else None)
    ncons = _normalised(cons, norm.mean, norm.scale)
    keys = jax.random.split(jax.random.key(11), 6)
    x_t = 0.01 * jax.random.normal(keys[0], (S, 3))
    mean = x_t + step / norm.scale + 0.002 * jax.random.normal(keys[1], (S, 3))
    std = 0.002 + 0.003 * jax.random.uniform(keys[2], (S, 3))
    score, g = jax.random.normal(keys[3], (S,)), norm.encode(goal)

    @jax.jit
    def both(u, j):
        pred = beam_module.beam_predictive(mean, std, x_t, x_t - 0.01, j, ncons, cons, norm, 1.0, None, goal=g,
                                           horizon=horizon, candidates=S)  # fmt: skip
        cand, _, logp, total = beam_module.score_predictive(u, pred, mean, std, x_t, score, j, cons, norm, None,
                                                            goal=g, horizon=horizon)  # fmt: skip
        top, index = jax.lax.top_k(total.reshape(-1), S)
        draws = jnp.full((horizon - 2, *u.shape), 0.5).at[j - 1].set(u)  # every step's: the call reads row j - 1
        fused = beam_module.select_candidates(draws, pred, mean, std, x_t, score, j, cons, norm,
                                              goal=g, horizon=horizon, k=S)  # fmt: skip
        seen = jnp.stack([pred.wide.any(), (score[:, None] + logp > total).any()])  # widened, penalised
        return (top, index, cand.reshape(-1, 3)[index], logp.reshape(-1)[index]), fused, seen

    widened = 0
    for n, j in enumerate((1, 7, horizon - 3, horizon - 2)):
        expected, fused, seen = both(beam_module.step_draws(keys[4 + n % 2], S, S, 3), j)
        widened += np.asarray(seen, int)
        np.testing.assert_array_equal(fused[1], expected[1])
        for a, b in zip(fused, expected, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    assert (widened > 0).all() or not spheres, widened


def test_kernel_top_k_is_lax_top_k_bit_for_bit():
    """``cpu_kernel.top_k`` returns what ``lax.top_k`` returns: values and indices, ties to the
    lower index (the beam search's masked NEG scores), NaN, ±inf and ±0 in total order, leading
    axes, vmapped, and k = 1 and k = N; a bad k is refused."""
    x = jax.random.normal(jax.random.key(9), (4, 625))
    x = x.at[0, ::3].set(-1e30).at[1, 100:140].set(0.25)  # ties: masked candidates, a run of equal scores
    special = jnp.array([jnp.nan, -jnp.nan, jnp.inf, -jnp.inf, 0.0, -0.0, 1.0, 1.0, -2.0, jnp.nan])
    x = x.at[2, :10].set(special).at[3, 600:].set(-jnp.inf)
    for k in (1, 25, 625):
        for a, b in zip(jax.jit(lambda x: cpu_kernel.top_k(x, k))(x), jax.lax.top_k(x, k), strict=True):  # noqa: B023
            np.testing.assert_array_equal(np.asarray(a).view(np.int32), np.asarray(b).view(np.int32))
    rows = x.reshape(2, 2, 625)
    for a, b in zip(jax.vmap(lambda r: cpu_kernel.top_k(r, 25))(rows), jax.lax.top_k(rows, 25), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="1 <= k <= N"):
        cpu_kernel.top_k(x, 626)
    with pytest.raises(ValueError, match="float32"):
        cpu_kernel.top_k(x.astype(jnp.float16), 3)


def test_kernel_ndtri_is_jax_ndtri():
    """``cpu_kernel.ndtri`` agrees with ``jax.scipy.special.ndtri`` to a few float32 ulps over
    the centre, both tails down to 1e-37 and the float32 uniforms next to 1, at the branch
    points, gives ±inf at 0 and 1 and NaN outside [0, 1], keeps any shape, and vmaps; other
    dtypes are refused. (Denormal p read as 0 here, -inf; XLA's gives 0 there.)"""
    rng = np.random.default_rng(0)
    p = np.concatenate([rng.uniform(size=20000), 10.0 ** rng.uniform(-37, 0, 20000),
                        1 - 10.0 ** rng.uniform(-7.2, 0, 20000)]).astype(np.float32)  # fmt: skip
    ours, theirs = np.asarray(jax.jit(cpu_kernel.ndtri)(p)), np.asarray(jax.scipy.special.ndtri(p))
    np.testing.assert_allclose(ours, theirs, rtol=2e-6, atol=2e-6)
    edges = np.array([0.0, 1.0, -0.1, 1.5, np.nan, 0.5, np.exp(-2), 1 - np.exp(-2)], np.float32)
    got = np.asarray(cpu_kernel.ndtri(edges))
    np.testing.assert_array_equal(got[:2], [-np.inf, np.inf])
    assert np.isnan(got[2:5]).all() and got[5] == 0.0
    np.testing.assert_allclose(got[6:], jax.scipy.special.ndtri(edges[6:]), rtol=1e-6)
    grid = jnp.asarray(p[:600].reshape(2, 3, 100))
    np.testing.assert_allclose(jax.vmap(cpu_kernel.ndtri)(grid), jax.scipy.special.ndtri(grid), rtol=2e-6, atol=2e-6)
    with pytest.raises(ValueError, match="float32"):
        cpu_kernel.ndtri(jnp.zeros(3, jnp.float16))


def test_streaming_through_the_kernel_equals_the_xla_stream(monkeypatch):
    """``stream_step`` decodes its one history by the compiled step (one beam) where the kernel
    is on: the setpoints equal the XLA stream's (float32 rounding), measured positions included.
    (Beam 1 through the kernel against XLA ops: ``test_generate.py``'s width-one test.)"""
    beams = 4
    model, start, goal, items = _problem()
    cons = gj.Constraints.combine(3, items)
    streams = []
    for on in (False, True):
        monkeypatch.setattr(cache_module, "CPU_KERNEL", on)
        jax.clear_caches()
        state = gj.stream_init(model, start, goal, key=jax.random.key(4), beam_size=beams, horizon=16)
        assert state.kernel == on
        points = []
        for i in range(15):
            observed = points[-1] + 0.002 if i == 5 else None  # one measured position
            state, setpoint = gj.stream_step(model, state, cons, observed=observed)
            points.append(np.asarray(setpoint))
        streams.append(np.stack(points))
    jax.clear_caches()
    np.testing.assert_allclose(streams[1], streams[0], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("case", ["bounds, bridge via, spheres", "exact gaussian via, no bounds", "deep tail, cooled"])
def test_guided_select_equals_the_xla_scores(case, monkeypatch):
    """``cpu_kernel.guided_select`` (the guided predictive from the raw constraints, the truncated
    draws, widened draws near spheres, log-densities, penalties, top-k) gives every candidate the
    position, log-density and total that XLA's ``beam.score_draws`` gives it, and each beam XLA's
    feasibility, with the constraints' kinds unknown to the program (as in a streaming tick):
    boxes that clip and a goal kept reachable, a via point of either method (one met exactly), the
    deep tail's Newton quantile, all intervals open, and the last steps."""
    from guided_jax.decode.beam import EXPLORE_NEAR_OBSTACLES, NEAR_MARGIN, OBSTACLE_LOOKAHEAD
    from guided_jax.decode.generate import VIA_TOLERANCE, _normalised

    monkeypatch.setattr(beam_module, "CPU_PENALTY", False)
    monkeypatch.setattr(truncated_module, "CPU_NDTRI", False)
    model, _, _, _ = _problem()
    norm, B, R, horizon = model.normalizer, 4, 6, 16
    origin, step = norm.decode(jnp.zeros(3)), jnp.array([0.02, 0.0, 0.0])
    goal, temperature = origin + 15 * step, 1.0
    keys = jax.random.split(jax.random.key(12), 6)
    x_t = 0.01 * jax.random.normal(keys[0], (B, 3))
    mean = x_t + step / norm.scale + 0.002 * jax.random.normal(keys[1], (B, 3))
    std = 0.002 + 0.003 * jax.random.uniform(keys[2], (B, 3))
    if case == "bounds, bridge via, spheres":
        items = [gj.PositionBounds(origin - 1.0, origin + jnp.array([0.2, 1.0, 1.0])),
                 gj.VelocityBounds(jnp.full(3, -0.025), jnp.full(3, 0.025)),
                 gj.AccelerationBounds(jnp.full(3, -0.01), jnp.full(3, 0.01)),
                 gj.ViaPoint(9, origin + 9 * step + 0.01, sigma=0.01),
                 gj.SphereObstacles(jnp.stack([origin + 12 * step, origin]), jnp.array([0.05, 0.1]))]  # fmt: skip
    elif case == "exact gaussian via, no bounds":
        items = [gj.ViaPoint(7, origin + 7 * step, sigma=0.01, method="gaussian"),  # met exactly at j = 7
                 gj.ViaPoint(12, origin + 12 * step, sigma=0.02, method="gaussian")]  # fmt: skip
    else:  # the model wants 36 cm a step along x, the bound allows 5 cm, ~7.7 (cooled) stds away: log p < -30,
        # where Newton's steps move the asymptotic start by ~1e-4 (m)
        mean, std = x_t + 18 * step + 0.002 * jax.random.normal(keys[1], (B, 3)), jnp.full((B, 3), 0.057)
        items = [gj.VelocityBounds(jnp.full(3, -0.05), jnp.full(3, 0.05))]
        temperature = 0.7
        assert float(((x_t + 0.05 - mean) / (std * temperature))[:, 0].max()) < -7.5  # the upper end, in stds
    cons = gj.Constraints.combine(3, items, max_via=2)
    g = norm.encode(goal)
    draws = jax.random.uniform(keys[3], (horizon - 2, B, R, 3), minval=1e-7)
    score = jax.random.normal(keys[4], (B,))

    @jax.jit
    def both(j):
        ncons = _normalised(cons, norm.mean, norm.scale)
        cand, ok, logp, total = beam_module.score_draws(
            draws[j - 1], mean, std, x_t, x_t - 0.01, score, j, ncons, cons, norm, temperature, None, goal=g,
            horizon=horizon,
        )  # fmt: skip
        fused = cpu_kernel.guided_select(
            draws, mean, std, x_t, x_t - 0.01, score, temperature, j, g, norm, cons, horizon=horizon,
            lookahead=OBSTACLE_LOOKAHEAD, widen=EXPLORE_NEAR_OBSTACLES, near=1 + NEAR_MARGIN, grow=1 + SEARCH_MARGIN,
            tolerance=VIA_TOLERANCE, k=B * R,
        )  # fmt: skip
        return (cand.reshape(-1, 3), logp.reshape(-1), total.reshape(-1), ok[:, 0]), fused

    for j in (1, 7, horizon - 3, horizon - 2):
        (cand, logp, total, ok), (top, index, x, x_logp, feasible) = both(j)
        assert sorted(np.asarray(index).tolist()) == list(range(B * R))  # every candidate, best first
        assert (np.diff(np.asarray(top)) <= 0).all()
        order = np.asarray(index)
        np.testing.assert_allclose(x, cand[order], rtol=1e-5, atol=2e-5)
        np.testing.assert_allclose(x_logp, logp[order], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(top, total[order], rtol=1e-4, atol=1e-3)
        np.testing.assert_array_equal(feasible, ok)

    def select(last, score, cons, j):  # k = 3: vmapped over problems with their own beams and constraints
        return cpu_kernel.guided_select(
            draws, mean, std, last, last - 0.01, score, temperature, j, g, norm, cons, horizon=horizon,
            lookahead=OBSTACLE_LOOKAHEAD, widen=EXPLORE_NEAR_OBSTACLES, near=1 + NEAR_MARGIN, grow=1 + SEARCH_MARGIN,
            tolerance=VIA_TOLERANCE, k=3,
        )  # fmt: skip

    other = dataclasses.replace(cons, velocity=gj.Constraints.create(3, velocity=(-0.01, 0.01)).velocity)
    stacked = jax.tree.map(lambda *a: jnp.stack(a), cons, other)
    batch = (jnp.stack([x_t, x_t[::-1]]), jnp.stack([score, -score]), stacked)
    vmapped = jax.jit(jax.vmap(select, in_axes=(0, 0, 0, None)))(*batch, 7)
    for n in range(2):
        alone = jax.jit(select)(*jax.tree.map(lambda a: a[n], batch), 7)  # noqa: B023
        for a, b in zip(vmapped, alone, strict=True):
            np.testing.assert_array_equal(a[n], b)
