"""Every random stream and key salt of isojax, in one registry.

Two kinds of randomness are derived from the caller's key (docs/design.md §5):

- **Counter-based streams** (:class:`Stream`): the JAX kernels hash a proposal
  counter with two seed words per stream (:func:`isojax._kernels.stream`). Two
  uses of one stream number with the same counters give *the same* uniforms, so
  a stream is shared only where common random numbers are the point (the value
  and the gradient of :func:`isojax.integrate` read ``INTERIOR_XI`` /
  ``INTERIOR_ETA`` at the same counters, so one pass gives both).
- **Key salts** (:class:`Salt`): ``jax.random.fold_in(key, salt)`` derives an
  independent key for one purpose. Chunk and batch indices are folded in *after*
  a salt, never in its place, so an index can never equal a salt.

Both enums are ``@unique``; ``tests/test_streams.py`` checks that no module uses a
literal stream number or salt instead of these names, and that distinct streams
are uncorrelated.
"""

from __future__ import annotations

import enum

import jax
import jax.numpy as jnp
import numpy as np

from ._aot import kernel

__all__ = [
    "Stream",
    "Salt",
    "Mix",
    "stream",
    "unit",
    "seeds_from_key",
    "derive",
    "interior_uniforms",
    "numpy_rng",
]

# XLA's CPU loop fusion computes each output element on its own, so a hash that
# yields several words at once would be recomputed for each word used. Each
# uniform is therefore its own stream: Wellons' "triple32" (a 32-bit integer
# hash with near-ideal avalanche) of the proposal counter offset by two seed words.
N_SEEDS = 32  # two words per stream


@enum.unique
class Stream(enum.IntEnum):
    """Counter-based streams of :func:`isojax._kernels.stream` (two seed words each)."""

    SLOT = 0  # i.i.d. proposals: the alias slot (32 bits)
    COIN = 1  # ... the alias coin
    XI = 2  # ... the first chart coordinate
    ETA = 3  # ... the second chart coordinate
    U = 4  # ... the rejection uniform
    STRATIFIED_XI = 5  # stratified proposals (region given)
    STRATIFIED_ETA = 6
    STRATIFIED_U = 7
    INTERIOR_XI = 8  # integrate and its gradient: per (cell, chart) region
    INTERIOR_ETA = 9
    CREASE = 12  # gradient crease points, per cell face


if 2 * max(Stream) + 1 >= N_SEEDS:  # pragma: no cover - a registry edit gone wrong
    raise ImportError(f"stream {max(Stream)} needs more than {N_SEEDS} seed words")


@enum.unique
class Salt(enum.IntEnum):
    """``fold_in`` salts: one independent key per purpose."""

    STRATIFIED_ROUNDING = 0x5747  # numpy rng of the stratified randomised rounding
    POISSON = 0x9D5  # Poisson-disk darts (initial and gap filling)
    POISSON_COUNT = 0xC0  # the count-mode pilot area
    GRADIENT = 0x6A7D  # integrate_grad's seeds
    CHUNK_PILOT = 0x5CA1  # isojax.scale: per-chunk pilot areas (then the chunk id)
    CHUNK_SAMPLE = 0x5CA2  # ... per-chunk proposals (then round, chunk id)
    CHUNK_PICK = 0x5CA3  # ... the host rng of the multinomial split and subset
    CHUNK_MPS = 0x5CA4  # ... per-chunk Poisson-disk darts (then the chunk id)
    CHUNK_INTEGRATE = 0x5CA5  # ... per-chunk integrate (then chunk id, block)
    CHUNK_TABLE = 0x150  # ... the fixed key of isosurface()'s pilot (data independent)


@enum.unique
class Mix(enum.IntEnum):
    """32-bit constants xor-ed into a counter's high word, one per kind of counter."""

    REGION = 0x85EBCA6B  # (cell, chart) region ids of integrate and gradients
    FACE = 0x68E31DA4  # cell-face hashes of the gradient's crease points


# Fibonacci hashing (2^64 / golden ratio): the Poisson-disk grid's hash table of
# cell keys (isojax._grid); not a random stream, but written here with the others
FIB64 = 0x9E3779B97F4A7C15


def triple32(x):
    """Wellons' 32-bit integer hash (near-ideal avalanche)."""
    x = x ^ (x >> jnp.uint32(17))
    x = x * jnp.uint32(0xED5AD4BB)
    x = x ^ (x >> jnp.uint32(11))
    x = x * jnp.uint32(0xAC4C1B51)
    x = x ^ (x >> jnp.uint32(15))
    x = x * jnp.uint32(0x31848BAB)
    return x ^ (x >> jnp.uint32(14))


def stream(seeds, k: Stream, lo, hi):
    """32 random bits of stream ``k`` for proposal number ``hi * 2**32 + lo``.

    ``hi`` may be a scalar (one batch never straddles a multiple of 2**32), in
    which case its mixing costs nothing per lane.
    """
    k = Stream(k)  # a number outside the registry is an error, not a new stream
    x = lo * jnp.uint32(0x9E3779B9) + seeds[2 * k]
    return triple32(triple32(x) ^ triple32(hi + seeds[2 * k + 1]))


def unit(bits):
    """uint32 -> float32 uniform on [0, 1) with 24 random bits."""
    return (bits >> jnp.uint32(8)).astype(jnp.float32) * jnp.float32(2.0**-24)


@kernel
@jax.jit
def seeds_from_key(key) -> jax.Array:
    """Seed words drawn from a JAX key (one threefry call, one dispatch)."""
    return jax.random.bits(key, (N_SEEDS,), jnp.uint32)


def derive(key: jax.Array, salt: Salt, *indices: int) -> jax.Array:
    """``fold_in(key, salt)``, then each index in turn."""
    key = jax.random.fold_in(key, int(salt))
    for i in indices:
        key = jax.random.fold_in(key, int(i))
    return key


def numpy_rng(key: jax.Array, salt: Salt) -> np.random.Generator:
    """A numpy Generator seeded from ``derive(key, salt)`` (host-side stages)."""
    data = np.asarray(jax.random.key_data(derive(key, salt)), dtype=np.uint32)
    return np.random.default_rng(data.tolist())


def interior_uniforms(seeds, region_id, lanes):
    """The interior proposals ``(xi, eta)`` of integrate and its gradient.

    ``region_id`` (..., 1) uint32 is ``3 * cell + chart``; ``lanes`` (1, n) uint32
    the proposal numbers within a region. The value (:func:`isojax.integrate`) and
    the gradient (:mod:`isojax.gradients`) call this with the same ids, so they
    see the same points: that is what lets one pass give both.
    """
    hi = region_id ^ jnp.uint32(Mix.REGION)
    xi = unit(stream(seeds, Stream.INTERIOR_XI, lanes, hi))
    eta = unit(stream(seeds, Stream.INTERIOR_ETA, lanes, hi))
    return xi, eta
