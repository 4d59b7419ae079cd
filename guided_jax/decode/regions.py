"""A run of small XLA ops compiled as one CPU kernel (an XLA "small call" region).

XLA's CPU runtime runs each fused op of a program as its own thunk, in a graph by data
dependence; where more than 8 of them are ready at once it hands half to its thread pool. In a
streaming tick (one decoder step, then ~40 ops on 25 candidates) that hand-over woke the pool's
second thread on every call, which cost this 2-core VM more than the ops themselves
(benchmarks/RESULTS.md, session 22). :func:`one_kernel` traces a function as a ``call`` tagged
``xla_cpu_small_call``, the tag XLA's own small-while-loop hoisting gives a loop it compiles
into one kernel, and ``inlineable="false"``, which keeps XLA from inlining the call first.

That kernel comes from XLA's classic emitter, which does not implement every fusion (reductions
over a batch of many rows: joint-space kinematics of 25 candidates fails with "Fusion kind not
implemented on CPU") nor custom calls: :func:`tracing` is True while a region is traced, and the
compiled CPU kernels (``cpu_kernel.switched_on``) are off inside it. So a caller compiles with
regions where they are known to work, and falls back to the plain program when compilation
fails (:func:`region_unsupported`). Some of the emitter's own checks abort the process instead
of raising: a region with an operand that XLA folds to a constant did (a penalty folded to zeros
without spheres). So a region should take only values known at run time alone (the program's
arguments, a custom call's outputs); the streaming tick's one region compiled in all 108
configurations swept in benchmarks/RESULTS.md (session 22). Regions are a CPU-only optimisation:
:func:`regions_available` is False on other backends and before jaxlib 0.10, the version measured.
"""

from __future__ import annotations

import functools
import threading

import jax

_state = threading.local()  # depth: regions being traced by this thread


MIN_JAXLIB = (0, 10)  # the versions measured (0.10.2): older XLAs may emit or check regions otherwise


def regions_available() -> bool:
    """Whether :func:`one_kernel` can tag a region here: a CPU backend and jaxlib >= 0.10."""
    import jaxlib

    return jax.default_backend() == "cpu" and _jaxlib_supports(jaxlib.__version__)


@functools.cache
def _jaxlib_supports(version: str) -> bool:  # once per version: read on every plain stream_step
    if tuple(int(p) for p in version.split(".")[:2]) < MIN_JAXLIB:
        return False
    try:
        from jax._src.xla_metadata import xla_metadata_value_p  # noqa: F401  (the value form's primitive)
    except ImportError:
        return False
    return True


def tracing() -> bool:
    """True while a :func:`one_kernel` region is traced (no custom calls may go in it)."""
    return getattr(_state, "depth", 0) > 0


def one_kernel(f, *args):
    """``f(*args)`` (arrays in, a pytree of arrays out), compiled by XLA's CPU backend as one kernel."""
    from jax.experimental.xla_metadata import set_xla_metadata

    def region(*args):
        _state.depth = getattr(_state, "depth", 0) + 1
        try:
            return f(*args)
        finally:
            _state.depth -= 1

    out = jax.jit(region, inline=False)(*args)  # a call of its own (jit inlines otherwise)
    tag = lambda x: set_xla_metadata(x, inlineable="false", xla_cpu_small_call="true")  # noqa: E731  (on the call)
    return jax.tree.map(tag, out)


def with_region_fallback(wanted: bool, run, give_up):
    """``run(True)`` (the program with its regions) where ``wanted``, else ``run(False)``; where the
    former does not compile (:func:`region_unsupported`), ``give_up(error)`` (the caller warns and
    remembers), then ``run(False)``. XLA refuses while compiling, before any donated input is used."""
    if wanted:
        try:
            return run(True)
        except jax.errors.JaxRuntimeError as error:
            if not region_unsupported(error):
                raise
            give_up(error)
    return run(False)


def region_unsupported(error: Exception) -> bool:
    """Whether ``error`` is XLA's refusal to compile a region (then compile without regions)."""
    text = str(error)
    return isinstance(error, jax.errors.JaxRuntimeError) and (
        "not implemented on CPU" in text or "Failed to materialize symbols" in text
    )
