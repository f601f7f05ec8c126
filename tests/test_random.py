"""Counter-based RNG: reference values, distribution sanity, stream independence, ids."""
import hashlib

import numpy as np

from graspforge.stages.common.randomness import GAMMA, hash_ids, normal, splitmix64, uniform

MASK = (1 << 64) - 1


def _ref_splitmix64_stream(seed: int, n: int) -> list[int]:
    """The reference splitmix64.c algorithm, in plain Python integers."""
    out, x = [], seed
    for _ in range(n):
        x = (x + 0x9E3779B97F4A7C15) & MASK
        z = x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
        out.append(z ^ (z >> 31))
    return out


def test_splitmix64_published_values():
    # Published first outputs of splitmix64 seeded with 1234567.
    expected = [6457827717110365317, 3203168211198807973, 9817491932198370423]
    assert _ref_splitmix64_stream(1234567, 3) == expected
    states = np.array([(1234567 + k * int(GAMMA)) & MASK for k in range(3)], dtype=np.uint64)
    assert [int(x) for x in splitmix64(states)] == expected


def test_splitmix64_matches_reference_on_random_states():
    rng = np.random.default_rng(3)
    states = rng.integers(0, 2**63, size=50, dtype=np.int64).astype(np.uint64) * np.uint64(2)
    got = splitmix64(states)
    for s, g in zip(states, got):
        assert int(g) == _ref_splitmix64_stream(int(s), 1)[0]


def test_uniform_open_interval_and_moments():
    u = uniform(np.arange(200, dtype=np.uint64), 500, 3)
    assert u.shape == (200, 500, 3) and u.dtype == np.float64
    assert (u > 0).all() and (u < 1).all()
    assert abs(u.mean() - 0.5) < 0.003          # 3e5 draws: sd of mean ~5e-4
    assert abs(u.var() - 1 / 12) < 0.002
    # each dim and each sample position is uniform too (no stuck counters)
    assert np.allclose(u.mean(axis=(0, 1)), 0.5, atol=0.005)


def test_normal_moments():
    z = normal(np.arange(100, dtype=np.uint64), 1000, 5)
    assert z.shape == (100, 1000, 5)
    assert abs(z.mean()) < 0.01
    assert abs(z.std() - 1.0) < 0.01
    assert abs(np.mean(z**4) - 3.0) < 0.1       # Gaussian kurtosis


def test_keys_independent_and_prefix_stable():
    a = uniform(np.array([1, 2], dtype=np.uint64), 20000, 1)[:, :, 0]
    assert abs(np.corrcoef(a[0], a[1])[0, 1]) < 0.03
    # neighbouring keys do not give shifted copies of one stream
    assert not np.isin(a[0][:100], a[1]).any()
    # a stream does not depend on which other keys are drawn with it, nor on n
    alone = uniform(np.array([2], dtype=np.uint64), 50, 1)
    assert np.array_equal(alone[0], uniform(np.array([7, 2, 9], dtype=np.uint64), 80, 1)[1, :50])


def test_hash_ids_stable_nonnegative_distinct():
    idx = np.arange(100000, dtype=np.int64)
    ids = hash_ids("obj", "antipodal", idx)
    assert ids.dtype == np.int64 and (ids >= 0).all()
    assert len(np.unique(ids)) == len(ids)
    assert np.array_equal(ids, hash_ids("obj", "antipodal", idx))
    assert not np.isin(hash_ids("obj2", "antipodal", idx[:1000]), ids).any()
    assert not np.isin(hash_ids("obj", "user", idx[:1000]), ids).any()
    # independent recomputation of the documented formula for one index
    h = int.from_bytes(hashlib.blake2b(b"obj\x00antipodal", digest_size=8).digest(), "little")
    k = 12345
    inner = _ref_splitmix64_stream(k, 1)[0]  # splitmix64(x) = one step from state x
    outer = _ref_splitmix64_stream(h ^ inner, 1)[0]
    assert int(ids[k]) == outer >> 1


def test_normal_planar_layout_prefix_and_key_independence():
    from graspforge.stages.common.randomness import normal_planar
    keys = np.array([5, 9, 11], dtype=np.uint64)
    p = normal_planar(keys, 40, 13)
    assert p.shape == (13, 3, 40) and p.flags.c_contiguous
    assert np.array_equal(np.moveaxis(p, 0, -1), normal(keys, 40, 13))
    # a key's stream: independent of the other keys, and of n (prefix stable)
    assert np.array_equal(normal_planar(keys[1:2], 25, 13)[:, 0], p[:, 1, :25])
    # the two normals of one Box–Muller pair are uncorrelated and independent
    z = normal_planar(np.arange(50, dtype=np.uint64), 2000, 2)
    assert abs(np.corrcoef(z[0].ravel(), z[1].ravel())[0, 1]) < 0.01
    assert abs(np.mean(z[0] ** 2 * z[1] ** 2) - 1.0) < 0.03   # independent: E[x²y²] = 1


def test_normal_tails_and_symmetry():
    z = normal(np.arange(200, dtype=np.uint64), 5000, 1).ravel()  # 1e6 draws
    assert abs(np.mean(np.abs(z) > 1.959964) - 0.05) < 0.001
    assert abs(np.mean(np.abs(z) > 3.0) - 0.0026998) < 0.0002
    assert abs(np.mean(z > 0) - 0.5) < 0.002
