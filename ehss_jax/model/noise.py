"""Sensor and load noise: counter-based Threefry-2x32 on one (batch,) array per word.

Sample k of a run draws four standard normals from the run's key and the counter
(k, i), i = 0, 1: two Threefry-2x32 blocks (20 rounds, Salmon et al.), so every
sample's noise is a pure function of (key, k) as with ``jax.random.fold_in``, but
with two blocks per sample instead of three and with each word kept as its own
value. Under vmap every word is then one contiguous (batch,) array and the 20
rounds fuse into straight-line vector code (61 ns per row and sample if the four
were stacked into one (batch, 4) array, see :func:`normals4`); ``jax.random.normal(fold_in(key, k),
(4,))`` spends its time in two 5-iteration loops over (batch, 4) arrays and cost
a third of the closed loop's time outside the plant (measured in
benchmarks/RESULTS.md). The block function is checked bit for bit against
``jax.extend.random.threefry_2x32`` in the tests.

References:
    J. K. Salmon, M. A. Moraes, R. O. Dror, D. E. Shaw, "Parallel random numbers: as
    easy as 1, 2, 3", SC 2011.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_ROT = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotl(x, r):
    return (x << np.uint32(r)) | (x >> np.uint32(32 - r))


def threefry2x32(k0, k1, x0, x1):
    """Threefry-2x32 with 20 rounds: the block (x0, x1) under key (k0, k1), all uint32."""
    ks = (k0, k1, k0 ^ k1 ^ _PARITY)
    x0 = x0 + ks[0]
    x1 = x1 + ks[1]
    for i in range(5):
        for r in _ROT[i % 2]:
            x0 = x0 + x1
            x1 = _rotl(x1, r)
            x1 = x1 ^ x0
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x0, x1


def _normal(bits):
    """Standard normal from 32 random bits (as ``jax.random.normal``: erfinv of a uniform on (-1, 1))."""
    f = jax.lax.bitcast_convert_type((bits >> np.uint32(9)) | np.uint32(0x3F800000), jnp.float32)
    u = jnp.maximum(2.0 * (f - 1.0) - 1.0, np.nextafter(np.float32(-1.0), np.float32(0.0)))
    return np.float32(np.sqrt(2.0)) * jax.lax.erf_inv(u)


def normals4(key, k, need=(True, True, True, True)):
    """Four float32 standard normals of sample k (int32 scalar) of the run with ``key``.

    Args:
        key: a ``jax.random`` key of the threefry implementation (the default).
        k: the sample counter.
        need: which of the four are used (static); the others are 0.0 and cost nothing, and
            a block neither of whose words is needed is not computed.

    Returns:
        a tuple of four float32 scalars. Not stacked into one array: under vmap a (batch, 4)
        result is one fusion that recomputes all 20 rounds for each of its four columns. XLA
        fuses each word's normal apart from its sibling's even so, recomputing the block's 20
        rounds for each (four chains per sample where two would do), so a word not drawn saves
        a whole chain (benchmarks/RESULTS.md, session 41).
    """
    kd = jax.random.key_data(key)
    k0, k1 = kd[0], kd[1]
    c = jnp.asarray(k).astype(jnp.uint32)
    # both blocks first, then the normals in order: with every word needed this traces the very
    # program it always did (a reordered one rounded a tuning run's noise otherwise, and its path moved)
    words = []
    for b in range(2):
        words += threefry2x32(k0, k1, c, np.uint32(b)) if need[2 * b] or need[2 * b + 1] else (None, None)
    return tuple(_normal(w) if n else jnp.zeros((), jnp.float32) for w, n in zip(words, need))
