"""``jax.random.uniform`` for threefry keys, bit for bit, with the hash unrolled.

On CPU, JAX lowers its threefry2x32 hash as a rolled loop of 5 iterations (to keep compile
times short), so XLA runs each round as its own pass over the whole array. A beam search draws
62 × 25 × 25 × 3 uniforms up front: on one CPU core JAX's loop took 1.58 ms for them and this
unrolled hash, one fused pass, 0.25 ms (a beam-25 ``generate`` 1.9-2.5 ms faster, of ~29). It computes
what ``jax.random.uniform`` computes for the default (partitionable) threefry keys, bit for
bit under jit (tested); any other key implementation, or the non-partitionable threefry
stream, goes to ``jax.random.uniform`` itself.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotate_left(x, bits: int):
    return (x << np.uint32(bits)) | (x >> np.uint32(32 - bits))


def threefry2x32(key1, key2, x1, x2):
    """The Threefry-2x32 hash (20 rounds) of counts ``(x1, x2)`` under key ``(key1, key2)``
    (uint32, broadcasting), unrolled: JAX's ``threefry2x32_p`` computes the same."""
    ks = (key1, key2, key1 ^ key2 ^ _PARITY)
    x = [x1 + ks[0], x2 + ks[1]]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x[0] = x[0] + x[1]
            x[1] = x[0] ^ _rotate_left(x[1], r)
        x[0] = x[0] + ks[(i + 1) % 3]
        x[1] = x[1] + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x[0], x[1]


def _is_partitionable_threefry(key) -> bool:
    return str(jax.random.key_impl(key)) == "threefry2x32" and bool(jax.config.jax_threefry_partitionable)


def _unrolled_key_data(key):
    """(typed key, its uint32 key data (2,)) of one key (typed, or legacy key data), the data None
    where the unrolled hash does not compute jax.random's stream (other implementations, the
    non-partitionable threefry stream, a batch of keys): the caller then calls jax.random."""
    if not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(key)
    if key.shape != () or not _is_partitionable_threefry(key):
        return key, None
    return key, jax.random.key_data(key)


def uniform(key: PRNGKeyArray, shape: tuple[int, ...], minval: float, maxval: float) -> Float[Array, "..."]:
    """``jax.random.uniform(key, shape, minval=minval, maxval=maxval)`` in float32 for one key
    (a typed key or legacy uint32 key data, under the default implementation)."""
    key, k = _unrolled_key_data(key)
    size = math.prod(shape)
    if k is None or size >= 2**32:
        return jax.random.uniform(key, shape, minval=minval, maxval=maxval)
    counts = jax.lax.iota(jnp.uint32, size).reshape(shape)  # the low words; sizes < 2^32 have zero high words
    hi, lo = threefry2x32(k[0], k[1], jnp.zeros_like(counts), counts)
    mantissa = ((hi ^ lo) >> np.uint32(9)) | np.array(1.0, np.float32).view(np.uint32)  # [1, 2)
    floats = jax.lax.bitcast_convert_type(mantissa, jnp.float32) - 1.0
    low, high = jnp.float32(minval), jnp.float32(maxval)
    return jax.lax.max(low, floats * (high - low) + low)


def split(key: PRNGKeyArray, num: int) -> PRNGKeyArray:
    """``jax.random.split(key, num)`` (num,) typed keys, bit for bit, by the unrolled hash: the
    partitionable stream hashes the counts 0 .. num - 1 under the key (JAX's rolled loop took
    ~55 µs of a beam-25 ``generate`` for the 62 step keys on this CPU)."""
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    wrapped, k = _unrolled_key_data(key)
    if k is None or num >= 2**32:
        return jax.random.split(key, num)
    counts = jax.lax.iota(jnp.uint32, num)
    hi, lo = threefry2x32(k[0], k[1], jnp.zeros_like(counts), counts)
    data = jnp.stack([hi, lo], axis=-1)
    return jax.random.wrap_key_data(data, impl=jax.random.key_impl(wrapped)) if typed else data


_NORMAL_LOW = float(np.nextafter(np.float32(-1.0), np.float32(0.0)))


def normal(key: PRNGKeyArray, shape: tuple[int, ...]) -> Float[Array, "..."]:
    """``jax.random.normal(key, shape)`` in float32, bit for bit: sqrt(2) erfinv(u) of the
    uniforms in (-1, 1) that :func:`uniform` draws (JAX's rolled hash loop took ~60 µs of a
    ``generate`` for the latent's draws on this CPU)."""
    key, k = _unrolled_key_data(key)
    if k is None:
        return jax.random.normal(key, shape)
    return np.float32(math.sqrt(2)) * jax.lax.erf_inv(uniform(key, shape, _NORMAL_LOW, 1.0))
