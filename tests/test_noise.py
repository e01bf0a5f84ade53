"""The sample noise generator (ehss_jax.noise) against JAX's own Threefry and the normal law."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry_2x32
from scipy import stats

from ehss_jax.model import noise


def test_block_function_is_threefry_2x32_bit_for_bit():
    rng = np.random.default_rng(0)
    for _ in range(3):
        k = rng.integers(0, 2**32, size=2, dtype=np.uint32)
        x = rng.integers(0, 2**32, size=(2, 4096), dtype=np.uint32)
        ref = np.asarray(threefry_2x32(jnp.asarray(k), jnp.asarray(x.reshape(-1))))
        a, b = noise.threefry2x32(jnp.uint32(k[0]), jnp.uint32(k[1]), jnp.asarray(x[0]), jnp.asarray(x[1]))
        np.testing.assert_array_equal(np.concatenate([np.asarray(a), np.asarray(b)]), ref)


def _draws(n_keys=64, n_samples=1500, seed=1):
    keys = jax.random.split(jax.random.key(seed), n_keys)
    f = jax.jit(jax.vmap(lambda kk: jax.vmap(lambda i: jnp.stack(noise.normals4(kk, i)))(jnp.arange(n_samples))))
    return np.asarray(f(keys), dtype=np.float64)  # (keys, samples, 4)


def test_normals_follow_the_standard_normal_law():
    z = _draws()
    assert z.dtype == np.float64 and np.all(np.isfinite(z))
    flat = z.ravel()  # 384,000 draws
    assert abs(flat.mean()) < 5 * 1 / np.sqrt(flat.size)
    assert abs(flat.std() - 1.0) < 0.01
    for j in range(4):  # each of the four words, and the tails
        assert stats.kstest(z[..., j].ravel(), "norm").pvalue > 1e-3
    assert abs(np.mean(np.abs(flat) > 3.0) - 2 * stats.norm.sf(3.0)) < 3e-4


def test_normals_are_uncorrelated_across_words_samples_and_keys():
    z = _draws()
    n = z.shape[0] * z.shape[1]
    bound = 5 / np.sqrt(n)
    words = z.reshape(-1, 4)
    c = np.corrcoef(words.T)
    assert np.max(np.abs(c - np.eye(4))) < bound
    lag = np.mean(z[:, 1:, 0] * z[:, :-1, 0])  # consecutive samples of one run
    assert abs(lag) < bound
    across = np.mean(z[1:, :, 0] * z[:-1, :, 0])  # neighbouring keys, same sample
    assert abs(across) < bound


def test_noise_is_a_function_of_key_and_sample_only():
    key = jax.random.key(7)
    a = np.asarray(jnp.stack(noise.normals4(key, 123)))
    b = np.asarray(jax.jit(lambda k: jnp.stack(noise.normals4(key, k)))(jnp.int32(123)))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, np.asarray(jnp.stack(noise.normals4(key, 124))))
    assert not np.array_equal(a, np.asarray(jnp.stack(noise.normals4(jax.random.key(8), 123))))


def test_words_not_needed_are_zero_and_the_others_unchanged():
    key = jax.random.key(3)
    full = [np.asarray(w) for w in noise.normals4(key, 57)]
    for need in [(True, False, True, False), (False, False, True, True), (False, True, False, False),
                 (False, False, False, False)]:
        part = [np.asarray(w) for w in noise.normals4(key, 57, need)]
        for j in range(4):
            if need[j]:
                np.testing.assert_array_equal(part[j], full[j])
            else:
                assert part[j] == 0.0
