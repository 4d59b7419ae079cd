"""The beam-search decoder step, the candidates' obstacle penalty, the selection's top-k and the
normal quantile of their draws, as compiled CPU calls (XLA FFI custom calls).

XLA CPU runs a KV-cached beam step of the decoder as ~170 small ops of ~1 µs each (benchmarks/
RESULTS.md, session 10); ``beam_step.cc`` does the same step in one call (:func:`beam_step`, its
beams split over XLA's intra-op threads: ``THREADS``), ``swept_penalty.cc`` the swept-step
sphere penalty of every candidate in another (:func:`swept_penalty`), ``top_k.cc`` what
``lax.top_k`` computes (:func:`top_k`) and ``ndtri.cc`` what ``jax.scipy.special.ndtri`` does
(:func:`ndtri`); all include ``ffi_common.h``. The library is compiled
on first use with the machine's C++ compiler against the installed jaxlib's FFI headers,
cached in ``$GUIDED_JAX_CACHE`` (default ``~/.cache/guided_jax``) under a name that hashes the
sources, jaxlib version, compiler and CPU flags, and registered with XLA. Where no compiler is
found or the build fails, :func:`available` is False (with one warning) and decoding stays in
XLA ops. ``GUIDED_JAX_CPU_KERNEL=0`` turns every call off.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guided_jax.decode.kept import KeptWhileAlive

SOURCES = tuple(
    Path(__file__).with_name(name)
    for name in ("beam_step.cc", "swept_penalty.cc", "top_k.cc", "ndtri.cc", "beam_select.cc", "guided_select.cc")
)
HEADERS = tuple(
    Path(__file__).with_name(name)
    for name in ("ffi_common.h", "amx_dense.h", "normal.h", "swept.h", "top_k.h", "select.h", "guided.h")
)


# How many threads one call splits its beams (vmapped: its problems) over, the calling thread
# among them: 0, as many as XLA's intra-op thread pool has (beam-25 ``generate`` 26-28 % faster on
# this 2-core CPU: benchmarks/RESULTS.md, session 16); 1, the calling thread alone; n, n (the
# extra ones queued on that pool). Read when a program is traced; its default comes from the
# environment variable GUIDED_JAX_KERNEL_THREADS (the test suite sets 1: two workers share two cores).
def _threads_from_environment() -> int:
    value = os.environ.get("GUIDED_JAX_KERNEL_THREADS", "0").strip()
    if not value.isdigit():
        raise ValueError(f"GUIDED_JAX_KERNEL_THREADS must be an integer >= 0 (0: the pool size), got {value!r}")
    return int(value)


THREADS = _threads_from_environment()
# The pool threads that helped with one step spin for the next for up to GUIDED_JAX_KERNEL_LINGER_US
# microseconds (default 200, read once per process; 0: they return to the pool at once), so that
# the next step does not wait for a thread to wake: beam-25 ``generate`` at width 64 ~1-3 ms faster
# per call on this 2-core CPU (benchmarks/RESULTS.md, session 24). Lingering threads keep their
# core busy for that long after a search's last step.
# Whether the compiled step's dense products run on AMX tiles (``amx_dense.h``: x86 CPUs with AMX,
# Linux >= 5.16; results within ~1e-5 relative of float32's, 2x faster): None, where the kernel
# reports them usable (``tiles_available``); False, never. Read when the weights are packed
# (``pack_decoder``); GUIDED_JAX_TILES=0 in the environment sets False.
TILES: bool | None = False if os.environ.get("GUIDED_JAX_TILES", "1") == "0" else None
# The narrowest decoder whose products go on tiles: at width 32 the kernel's step was no faster
# with them (72.2 / 74.3 us per step, 25 beams), at width 64 faster (100.3 -> 88.0; session 23).
TILES_MIN_WIDTH = 64
TARGET = "guided_jax_beam_step"
PENALTY_TARGET = "guided_jax_swept_penalty"
TOP_K_TARGET = "guided_jax_top_k"
NDTRI_TARGET = "guided_jax_ndtri"
PACK_TILES_TARGET = "guided_jax_pack_tiles"
SELECT_TARGET = "guided_jax_beam_select"
PREFIX_TARGET = "guided_jax_beam_prefix"
GUIDED_SELECT_TARGET = "guided_jax_guided_select"
# -fno-trapping-math lets the compiler vectorise min/max and floor (the exp); no reassociation
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-w", "-fno-trapping-math", "-fno-math-errno")
if platform.machine().lower() in ("x86_64", "amd64"):
    FLAGS += ("-mprefer-vector-width=512",)  # the dense products in 16 lanes where AVX-512 is


def _compiler() -> str | None:
    return os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def library_path(compiler: str) -> Path:
    """Where the compiled kernel for these sources, jaxlib, compiler and CPU is cached."""
    import jaxlib

    digest = hashlib.sha256()
    sources = [p.read_bytes() for p in SOURCES + HEADERS]
    for part in (*sources, jaxlib.__version__.encode(), compiler.encode(), " ".join(FLAGS).encode(),
                 _cpu_flags().encode(), platform.machine().encode()):  # fmt: skip
        digest.update(part)
    root = Path(os.environ.get("GUIDED_JAX_CACHE", Path.home() / ".cache" / "guided_jax"))
    return root / "kernels" / f"beam_step-{digest.hexdigest()[:16]}.so"


def build(compiler: str) -> Path:
    """Compile ``SOURCES`` into the cache (atomically: concurrent builds race harmlessly)."""
    path = library_path(compiler)
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        out = Path(tmp) / path.name
        command = [compiler, *FLAGS, f"-I{jax.ffi.include_dir()}", *map(str, SOURCES), "-o", str(out)]
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode:
            names = ", ".join(p.name for p in SOURCES)
            raise RuntimeError(f"compiling {names} failed ({' '.join(command)}):\n{done.stderr[-2000:]}")
        os.replace(out, path)
    return path


@functools.cache
def available() -> bool:
    """Whether the kernel is built and registered with XLA (built on the first call)."""
    if os.environ.get("GUIDED_JAX_CPU_KERNEL", "1") == "0":
        return False
    compiler = _compiler()
    if compiler is None:
        warnings.warn("no C++ compiler found: beam decoding on CPU runs as XLA ops (slower)", stacklevel=2)
        return False
    global _library
    try:
        library = ctypes.cdll.LoadLibrary(str(build(compiler)))
        library.GuidedJaxTiles.restype = ctypes.c_int
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(library.GuidedJaxBeamStep), platform="cpu")
        jax.ffi.register_ffi_target(PENALTY_TARGET, jax.ffi.pycapsule(library.GuidedJaxSweptPenalty), platform="cpu")
        jax.ffi.register_ffi_target(TOP_K_TARGET, jax.ffi.pycapsule(library.GuidedJaxTopK), platform="cpu")
        jax.ffi.register_ffi_target(NDTRI_TARGET, jax.ffi.pycapsule(library.GuidedJaxNdtri), platform="cpu")
        jax.ffi.register_ffi_target(PACK_TILES_TARGET, jax.ffi.pycapsule(library.GuidedJaxPackTiles), platform="cpu")
        jax.ffi.register_ffi_target(PREFIX_TARGET, jax.ffi.pycapsule(library.GuidedJaxBeamPrefix), platform="cpu")
        jax.ffi.register_ffi_target(SELECT_TARGET, jax.ffi.pycapsule(library.GuidedJaxBeamSelect), platform="cpu")
        jax.ffi.register_ffi_target(GUIDED_SELECT_TARGET, jax.ffi.pycapsule(library.GuidedJaxGuidedSelect),
                                    platform="cpu")  # fmt: skip
    except (OSError, RuntimeError, AttributeError) as error:
        warnings.warn(f"the CPU beam-step kernel is unavailable ({error}); beam decoding runs as XLA ops", stacklevel=2)
        return False
    _library = library
    return True


_library: ctypes.CDLL | None = None


@functools.cache
def tiles_available() -> bool:
    """Whether the kernel can multiply on AMX tiles here (built for a CPU with them, and Linux
    lets this process use them)."""
    return available() and bool(_library.GuidedJaxTiles())


def tiles_on() -> bool:
    """What ``TILES`` means now (True where it is True but the tiles are unavailable: an error)."""
    if TILES is None:
        return tiles_available()
    if TILES and not tiles_available():
        raise RuntimeError("cpu_kernel.TILES is True but this CPU kernel has no AMX tiles")
    return bool(TILES)


def switched_on(switch: bool | None, name: str) -> bool:
    """What a module's kernel switch ``name`` means now: None, on CPUs where the kernel builds;
    True, on (an error where it cannot be built); False, off. Off, whatever the switch, while a
    one-kernel region is traced (``decode.regions``: no custom calls go in one)."""
    from guided_jax.decode import regions

    if regions.tracing():
        return False
    if switch is None:
        return jax.default_backend() == "cpu" and available()
    if switch and not available():
        raise RuntimeError(f"{name} is True but the CPU kernel could not be built (see the warning)")
    return bool(switch)


def _block_parts(block, *products):
    """A residual block's norm, then each product's weight and bias."""
    return [block.norm.scale, block.norm.offset] + [a for p in products for a in (p.weight, p.bias)]


def _tile_shape(inp: int, out: int) -> bool:
    """``amx_dense.h``'s ``tile_shape``: whether a product has tile blocks."""
    return inp % 32 == 0 and out % 16 == 0 and inp <= 4096


def pack_decoder(decoder) -> jax.Array:
    """Every weight of ``decoder`` as one float32 vector, products input-major (``x @ W``), in
    the order ``beam_step.cc``'s ``read_weights`` reads them; where ``tiles_on()`` and the decoder
    is at least ``TILES_MIN_WIDTH`` wide, followed (from a multiple of 16 floats) by the tile blocks
    of every product of a tile shape, in that order.
    A decoder of concrete arrays is packed now, even while a program is traced (one constant, not
    a call on every run: compiled-in weights, as ``StreamStepper`` has them)."""
    from guided_jax.decode.constraints import _is_concrete

    if _is_concrete(*jax.tree.leaves(decoder)):
        with jax.ensure_compile_time_eval():
            return _pack_decoder(decoder)
    return _pack_decoder(decoder)


def _pack_decoder(decoder) -> jax.Array:
    from guided_jax.model.attention import input_major

    decoder = input_major(decoder)  # a no-op on an input-major decoder
    parts = [decoder.embed.linear.weight, decoder.embed.linear.bias, decoder.embed.positions]
    for layer in decoder.layers:
        sa, ca, mlp = layer.self_attention, layer.cross_attention, layer.mlp
        parts += _block_parts(sa, sa.attention.query, sa.attention.key_value, sa.attention.out)
        parts += _block_parts(ca, ca.attention.query, ca.attention.out)  # its keys/values onto z: precomputed
        parts += _block_parts(mlp, mlp.hidden, mlp.out)
    if decoder.final_norm is not None:
        parts += [decoder.final_norm.scale, decoder.final_norm.offset]
    parts += [decoder.head.hidden.weight, decoder.head.hidden.bias, decoder.head.out.weight, decoder.head.out.bias]
    packed = jnp.concatenate([jnp.ravel(p).astype(jnp.float32) for p in parts])
    if not tiles_on() or decoder.embed.positions.shape[-1] < TILES_MIN_WIDTH:
        return packed
    products = [decoder.embed.linear.weight]  # in beam_step.cc's for_each_product order
    for layer in decoder.layers:
        sa, ca, mlp = layer.self_attention.attention, layer.cross_attention.attention, layer.mlp
        products += [sa.query.weight, sa.key_value.weight, sa.out.weight, ca.query.weight, ca.out.weight]
        products += [mlp.hidden.weight, mlp.out.weight]
    products += [decoder.head.hidden.weight, decoder.head.out.weight]
    size = -(-packed.shape[-1] // 16) * 16 + sum(w.size for w in products if _tile_shape(*w.shape))
    result = jax.ShapeDtypeStruct((*packed.shape[:-1], size), jnp.float32)
    call = jax.ffi.ffi_call(PACK_TILES_TARGET, result, vmap_method="expand_dims")
    data_dim = np.int64(decoder.head.out.weight.shape[-1] // 2)
    return call(packed, data_dim=data_dim, **_decoder_attributes(decoder))


_packed = KeptWhileAlive(4)  # decoder, tiles_on() -> its packed weights


def packed_weights(decoder) -> jax.Array | None:
    """``pack_decoder(decoder)`` of a concrete decoder, kept for the last few decoders packed (an
    immutable pytree: the same object, the same weights), so that calls with the same model
    pack them once (~0.3-0.4 ms per call at width 64 on this CPU, more than a beam-25 step);
    None for a traced decoder (the program packs it itself)."""
    tiles = tiles_on()
    kept = _packed.get(decoder, tiles)
    if kept is not None:  # concrete when kept, so still
        return kept
    from guided_jax.decode.constraints import _is_concrete

    if not _is_concrete(*jax.tree.leaves(decoder)):  # after the lookup: the walk costs
        return None
    packed = pack_decoder(decoder)
    _packed.put(decoder, packed, tiles)
    return packed


def _decoder_attributes(decoder) -> dict:
    """The decoder's dims as the compiled calls' attributes (beam_step and pack_tiles)."""
    layer = decoder.layers[0]
    return dict(
        dim=np.int64(decoder.embed.positions.shape[-1]), heads=np.int64(layer.self_attention.attention.heads),
        layers=np.int64(len(decoder.layers)), hidden=np.int64(layer.mlp.hidden.weight.shape[-1]),
        max_horizon=np.int64(decoder.embed.positions.shape[0]), velocity=np.int64(decoder.velocity_tokens),
        goal_offset=np.int64(decoder.goal_offset_tokens), pre_norm=np.int64(layer.self_attention.pre_norm),
    )  # fmt: skip


def _step_attributes(decoder, context_keys) -> dict:
    """The attributes of a decoder step's call (beam_step and beam_prefix): the dims, the latents'
    count (``context_keys`` (..., K)), the norms' eps and the std floor."""
    return dict(
        **_decoder_attributes(decoder), latents=np.int64(context_keys.shape[-1]),
        eps=np.float32(decoder.layers[0].self_attention.norm.eps), std_floor=np.float32(decoder.head.floor),
    )  # fmt: skip


def beam_step(decoder, weights, token, previous, parent, ancestors, goal, position, time, context_out,
              context_keys, context_values, kv):  # fmt: skip
    """One decoder step of every beam (shapes in ``beam_step.cc``'s header; ``context_values``
    latent-major, (L, H, K, dh), as ``cache._kernel_layout`` keeps them); returns mean, std
    (B, d), the ancestor table (B, S) and the cache ``kv`` (S, L, 2, B, D) with this step's
    keys/values at ``position``, written into ``kv``'s buffer (XLA copies it first only where
    ``kv`` is used again)."""
    if not available():
        raise RuntimeError("the CPU beam-step kernel is unavailable (see the warning)")
    (B, d), S = token.shape, ancestors.shape[-1]
    results = (
        jax.ShapeDtypeStruct((B, d), jnp.float32),
        jax.ShapeDtypeStruct((B, d), jnp.float32),
        jax.ShapeDtypeStruct((B, S), jnp.int32),
        jax.ShapeDtypeStruct(kv.shape, jnp.float32),
    )
    attributes = dict(**_step_attributes(decoder, context_keys), threads=np.int64(THREADS))
    step = jnp.stack([position, time]).astype(jnp.int32)
    return _beam_step_call(results, attributes)(
        weights, token, previous, parent.astype(jnp.int32), ancestors.astype(jnp.int32), goal, step, context_out,
        context_keys, context_values, kv,
    )  # fmt: skip


def beam_prefix(decoder, weights, goal, start, time, context_out, context_keys, context_values, *, beams: int,
                capacity: int):  # fmt: skip
    """The goal (position 0, time index ``time``) and ``start`` (position 1) decoded for beam 0 of a
    new cache (``beam_step.cc``'s ``BeamPrefixImpl``): returns the predictive mean, std (d,) of the
    next sample and the cache (capacity, L, 2, beams, D), of which only beam 0's rows of positions 0
    and 1 are written (the beams' ancestor tables must start at row 0; later positions are written
    by the steps before they are read)."""
    if not available():
        raise RuntimeError("the CPU beam-step kernel is unavailable (see the warning)")
    d, L, D = goal.shape[-1], len(decoder.layers), decoder.embed.positions.shape[-1]
    results = (
        jax.ShapeDtypeStruct((d,), jnp.float32),
        jax.ShapeDtypeStruct((d,), jnp.float32),
        jax.ShapeDtypeStruct((capacity, L, 2, beams, D), jnp.float32),
    )
    call = jax.ffi.ffi_call(PREFIX_TARGET, results, vmap_method="expand_dims")
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return call(f32(weights), f32(goal), f32(start), jnp.asarray(time, jnp.int32), f32(context_out),
                f32(context_keys), f32(context_values), **_step_attributes(decoder, context_keys))  # fmt: skip


def _beam_step_call(results, attributes):
    """The FFI call with ``results`` (the last: the cache, aliased to the last argument), as a
    function whose ``jax.vmap`` passes every argument with the new leading axis, of the batch's
    size for the cache (its buffer is the result's, so it must have its shape) and of size 1
    for the other unbatched ones (what ffi_call's ``expand_dims`` does, which would give the
    cache size 1 too). Nested vmaps add an axis per level."""
    call = jax.ffi.ffi_call(TARGET, results, vmap_method="expand_dims", input_output_aliases={10: 3})

    @jax.custom_batching.custom_vmap
    def batched(*args):
        return tuple(call(*args, **attributes))

    @batched.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = [a if b else a[None] for a, b in zip(args, in_batched, strict=True)]
        args[-1] = jnp.broadcast_to(args[-1], (axis_size, *args[-1].shape[1:]))
        wider = tuple(jax.ShapeDtypeStruct((axis_size, *r.shape), r.dtype) for r in results)
        return tuple(_beam_step_call(wider, attributes)(*args)), (True,) * len(results)

    return batched


def swept_penalty(last, cand, after, spheres, grow: float) -> jax.Array:
    """``spheres.penalty_major(cand, last) + spheres.penalty_major(after, cand)`` with the
    spheres grown ``grow`` times, as one call: coordinate-major end-effector points ``last``
    (3, B, 1), ``cand`` and ``after`` (3, B, R) (m); returns (B, R)."""
    if not available():
        raise RuntimeError("the CPU beam-step kernel is unavailable (see the warning)")
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    result = jax.ShapeDtypeStruct(cand.shape[1:], jnp.float32)
    call = jax.ffi.ffi_call(PENALTY_TARGET, result, vmap_method="expand_dims")
    return call(f32(last), f32(cand), f32(after), *_sphere_arrays(spheres), grow=np.float32(grow))


def _sphere_arrays(spheres) -> tuple:
    """The spheres as the calls read them: center (O, 3), radius, weight and active (O,), float32."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    radius = f32(spheres.radius)
    return f32(spheres.center), radius, jnp.broadcast_to(f32(spheres.weight), radius.shape), f32(spheres.active)


def beam_select(samples, guided_mean, guided_std, wide, mean, std, last, score, norm, goal, j, spheres, *,
                quantile: bool, horizon: int, lookahead: int, widen: float, grow: float, k: int):  # fmt: skip
    """One beam-search step's candidates, scores and top ``k`` as one call (``beam_select.cc``,
    shapes there): ``samples`` (S, B, R, d) are the uniform draws of every step (``quantile``: sample
    ``j`` reads row ``j - 1``, clamped) or the step's candidates (S = 1);
    the guided predictive (B, d) per beam, ``wide`` (B, R), the model's ``mean``/``std`` (B, d), the
    beams' ``last`` samples (B, d) and ``score`` (B,), the normaliser ``norm`` (end-effector points:
    ``norm.decode``), ``goal`` (d,), the sample index ``j`` and the ``spheres``. Returns the ``k``
    best totals (k,), their flat indices ``b * R + r`` (k,) int32, candidates (k, d) and log-densities
    (k,)."""
    if not available():
        raise RuntimeError("the CPU beam-step kernel is unavailable (see the warning)")
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    d = samples.shape[-1]
    results = (jax.ShapeDtypeStruct((k,), jnp.float32), jax.ShapeDtypeStruct((k,), jnp.int32),
               jax.ShapeDtypeStruct((k, d), jnp.float32), jax.ShapeDtypeStruct((k,), jnp.float32))  # fmt: skip
    call = jax.ffi.ffi_call(SELECT_TARGET, results, vmap_method="expand_dims")
    scale, offset = (f32(jnp.broadcast_to(a, (d,))) for a in (norm.scale, norm.mean))
    return call(
        f32(samples), f32(guided_mean), f32(guided_std), jnp.asarray(wide, bool), f32(mean), f32(std),
        jnp.log(f32(std)), f32(last), f32(score), scale, offset, f32(goal), jnp.asarray(j, jnp.int32),
        *_sphere_arrays(spheres), quantile=np.int64(quantile), horizon=np.int64(horizon),
        lookahead=np.int64(lookahead), widen=np.float32(widen), grow=np.float32(grow),
    )  # fmt: skip


def guided_select(draws, mean, std, last, previous, score, temperature, j, goal, norm, cons, *, horizon: int,
                  lookahead: int, widen: float, near: float, grow: float, tolerance: float, k: int):  # fmt: skip
    """One step's guided candidates, scores and top ``k`` as one call (``guided_select.cc``,
    shapes there), from the uniform ``draws`` (S, B, R, d) of every step (sample ``j`` reads row
    ``j - 1``, clamped), the model's ``mean``/``std`` (B, d), the beams' ``last`` and ``previous``
    samples (B, d) and ``score`` (B,), the ``temperature``, ``goal`` (d,, normalised), the
    normaliser ``norm`` and the constraints ``cons`` in data units, passed as they are (see the
    source). Returns the ``k`` best totals (k,), their flat indices ``b * R + r`` (k,) int32,
    candidates (k, d), log-densities (k,) and each beam's feasibility (B,) bool."""
    if not available():
        raise RuntimeError("the CPU beam-step kernel is unavailable (see the warning)")
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    B, d = draws.shape[-3], draws.shape[-1]
    results = (jax.ShapeDtypeStruct((k,), jnp.float32), jax.ShapeDtypeStruct((k,), jnp.int32),
               jax.ShapeDtypeStruct((k, d), jnp.float32), jax.ShapeDtypeStruct((k,), jnp.float32),
               jax.ShapeDtypeStruct((B,), bool))  # fmt: skip
    call = jax.ffi.ffi_call(GUIDED_SELECT_TARGET, results, vmap_method="expand_dims")
    scale, offset = (f32(jnp.broadcast_to(a, (d,))) for a in (norm.scale, norm.mean))
    boxes = [f32(end) for box in (cons.position, cons.velocity, cons.acceleration) for end in (box.lower, box.upper)]
    via, spheres = cons.via, cons.obstacles
    radius = f32(spheres.radius)
    return call(
        f32(draws), f32(mean), f32(std), jnp.log(f32(std)), f32(last), f32(previous), f32(score), f32(temperature),
        jnp.asarray(j, jnp.int32), scale, offset, f32(goal), *boxes, jnp.asarray(via.time, jnp.int32),
        f32(via.position), f32(via.sigma), jnp.asarray(via.active, bool), f32(spheres.center), radius,
        jnp.broadcast_to(f32(spheres.weight), radius.shape), jnp.asarray(spheres.active, bool),
        horizon=np.int64(horizon), lookahead=np.int64(lookahead), widen=np.float32(widen), near=np.float32(near),
        grow=np.float32(grow), tolerance=np.float32(tolerance), bridge=np.int64(via.method == "bridge"),
    )  # fmt: skip


def top_k(values, k: int) -> tuple[jax.Array, jax.Array]:
    """``jax.lax.top_k(values, k)`` bit for bit (float32 ``values`` (..., N), any leading axes):
    the k largest of each row, descending, ties to the lower index, floats in total order."""
    if not available():
        raise RuntimeError("the CPU beam-step kernel is unavailable (see the warning)")
    values = jnp.asarray(values)
    if values.dtype != jnp.float32 or values.ndim < 1 or not 1 <= k <= values.shape[-1]:
        raise ValueError(
            f"top_k: float32 values (..., N) and 1 <= k <= N expected; got {values.dtype}{values.shape}, k={k}"
        )
    shape = (*values.shape[:-1], k)
    results = (jax.ShapeDtypeStruct(shape, jnp.float32), jax.ShapeDtypeStruct(shape, jnp.int32))
    call = jax.ffi.ffi_call(TOP_K_TARGET, results, vmap_method="broadcast_all")
    return call(values, k=np.int64(k))


def ndtri(p) -> jax.Array:
    """``jax.scipy.special.ndtri(p)`` for float32 ``p`` of any shape (elementwise), as one call:
    the same rational approximation, to a few float32 ulps of jax's (its log differs)."""
    if not available():
        raise RuntimeError("the CPU beam-step kernel is unavailable (see the warning)")
    p = jnp.asarray(p)
    if p.dtype != jnp.float32:
        raise ValueError(f"ndtri: float32 p expected, got {p.dtype}")
    call = jax.ffi.ffi_call(NDTRI_TARGET, jax.ShapeDtypeStruct(p.shape, jnp.float32), vmap_method="broadcast_all")
    return call(p)
