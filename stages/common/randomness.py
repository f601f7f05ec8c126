"""Vectorised counter-based random numbers (private).

Every grasp (or candidate) gets its own 64-bit key; its ``n × dims`` numbers are a pure function
of ``(key, sample, dim)``. That gives each grasp an independent stream without a
``np.random.Generator`` per grasp, and makes a grasp's draws independent of which other grasps
are computed in the same call, of batch sizes and of scheduling.

The generator is SplitMix64 (Steele, Lea & Flood 2014; the reference ``splitmix64.c`` by
S. Vigna): the stream of a key ``k`` is ``mix(k' + (c + 1)·γ)`` for counters ``c = 0, 1, …``,
with ``k' = mix(k + γ)`` so nearby keys start at unrelated points of the sequence.
"""
from __future__ import annotations

import numpy as np

from graspforge.hashing import stable_u64 as _stable_u64

__all__ = ["GAMMA", "splitmix64", "uniform", "normal", "normal_planar", "hash_ids", "stable_u64"]

GAMMA = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_S32, _LO32 = np.uint64(32), np.uint64(0xFFFFFFFF)
_TWO_PI_2_32 = np.float32(2.0 * np.pi / 4294967296.0)


def _mix(z: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser of an ``uint64`` array (wrapping arithmetic)."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def splitmix64(x) -> np.ndarray:
    """One SplitMix64 step from state ``x``: ``mix(x + 0x9E3779B97F4A7C15)``.

    Parameters
    ----------
    x : array_like of uint64, any shape
        Generator states.

    Returns
    -------
    numpy.ndarray of uint64, same shape
        The output of the reference generator whose state is ``x`` (so the reference sequence of
        seed ``s`` is ``splitmix64(s), splitmix64(s + γ), splitmix64(s + 2γ), …``).
    """
    x = np.asarray(x, dtype=np.uint64)
    with np.errstate(over="ignore"):
        return _mix(x + GAMMA)


def _bits(keys: np.ndarray, n: int, dims: int) -> np.ndarray:
    """Raw ``uint64[G, n, dims]`` outputs of the per-key streams."""
    keys = np.asarray(keys, dtype=np.uint64).reshape(-1)
    ctr = np.arange(1, n * dims + 1, dtype=np.uint64).reshape(1, n, dims)
    with np.errstate(over="ignore"):
        start = splitmix64(keys).reshape(-1, 1, 1)
        return _mix(start + ctr * GAMMA)


def uniform(keys, n: int, dims: int) -> np.ndarray:
    """Uniform numbers in the open interval (0, 1), one stream per key.

    Parameters
    ----------
    keys : array_like of uint64, shape (G,)
        One key per stream (grasp).
    n, dims : int
        Samples per key and numbers per sample.

    Returns
    -------
    numpy.ndarray of float64, shape (G, n, dims)
        ``u[g, s, d] = (top 53 bits of stream_g[s·dims + d] + 0.5) / 2**53``; never 0 or 1.
    """
    # The top 53 bits fit in int64, whose conversion to float64 is exact and much faster than
    # numpy's uint64 one.
    b = (_bits(keys, n, dims) >> _S11).view(np.int64)
    u = b.astype(np.float64)
    u += 0.5
    u *= 1.0 / 9007199254740992.0
    return u


def normal_planar(keys, n: int, dims: int) -> np.ndarray:
    """Standard normal numbers, one stream per key, in planar layout ``(dims, G, n)``.

    Box–Muller on 32-bit uniforms: pair ``j`` (normals ``2j`` and ``2j+1``) of sample ``s``
    takes ONE 64-bit output of the key's stream, counter ``c = s·ceil(dims/2) + j``. Its high
    32 bits ``hi`` give the radius ``r = sqrt(−2 ln u1)``, ``u1 = (hi + 0.5)/2**32`` (float64),
    its low 32 bits ``lo`` the angle ``φ = 2π(lo − 2**31)/2**32`` in ``[−π, π)``;
    ``z[2j] = r cos φ``, ``z[2j+1] = r sin φ``.

    Precision: the angle and its cosine/sine are evaluated in float32 (numpy's vectorised
    float32 ``cos``/``sin``; ~10x cheaper than float64 here), so each normal carries a relative
    error of ~1e-7 (angle quantised to ~4e-7 rad). For the perturbations of A3 that is below a
    nanometre / 1e-7 rad, under the float32 resolution of the embree ray queries themselves;
    everything downstream (perturbed lines, hit distances, the force-closure test) is float64.
    32-bit radius uniforms bound ``|z|`` at ``sqrt(2·33·ln 2) ≈ 6.8`` (probability of a larger
    normal ~1e-11).

    Sample ``s`` depends only on ``(key, s)`` (the first ``n`` samples are the same for every
    larger ``n``), and the stream of a key does not depend on the other keys.

    Returns
    -------
    numpy.ndarray of float64, shape (dims, G, n), C-contiguous
    """
    keys = np.asarray(keys, dtype=np.uint64).reshape(-1)
    g = len(keys)
    half = (dims + 1) // 2
    ctr = (np.arange(n, dtype=np.uint64) * np.uint64(half)).reshape(1, 1, n) \
        + np.arange(1, half + 1, dtype=np.uint64).reshape(half, 1, 1)
    with np.errstate(over="ignore"):
        b = ctr * GAMMA
        b = b + splitmix64(keys).reshape(1, g, 1)  # (half, G, n) states
        t = np.empty_like(b)
        _mix_inplace(b, t)
    # 32-bit words as int64: exact, and much faster to convert than uint64
    np.right_shift(b, _S32, out=t)
    r = t.view(np.int64).astype(np.float64)
    r += 0.5
    r *= 1.0 / 4294967296.0
    np.log(r, out=r)
    r *= -2.0
    np.sqrt(r, out=r)
    np.bitwise_and(b, _LO32, out=t)
    w = t.view(np.int64)
    w -= 2147483648
    phi = w.astype(np.float32)
    phi *= _TWO_PI_2_32
    z = np.empty((2 * half, g, n), dtype=np.float64)
    np.multiply(r, np.cos(phi), out=z[0::2])
    np.multiply(r, np.sin(phi), out=z[1::2])
    return z[:dims]


def _mix_inplace(z: np.ndarray, t: np.ndarray) -> np.ndarray:
    """:func:`_mix` in place on ``z`` (``t``: scratch of the same shape)."""
    np.right_shift(z, _S30, out=t)
    z ^= t
    z *= _M1
    np.right_shift(z, _S27, out=t)
    z ^= t
    z *= _M2
    np.right_shift(z, _S31, out=t)
    z ^= t
    return z


def normal(keys, n: int, dims: int) -> np.ndarray:
    """Standard normal numbers, one stream per key (see :func:`normal_planar` for the method).

    :func:`uniform` and :func:`normal` of the same key read the same 64-bit outputs of the
    key's one stream, so they are correlated: derive separate keys (e.g.
    ``splitmix64(key ^ tag)``) when a caller needs both.

    Returns
    -------
    numpy.ndarray of float64, shape (G, n, dims)
        A view of :func:`normal_planar`'s array (``z[g, s, d] = planar[d, g, s]``).
    """
    return np.moveaxis(normal_planar(keys, n, dims), 0, -1)


def stable_u64(*parts: str) -> np.uint64:
    """:func:`graspforge.hashing.stable_u64` as a numpy ``uint64`` (for the mixing below)."""
    return np.uint64(_stable_u64(*parts))


def hash_ids(object_id: str, origin: str, index) -> np.ndarray:
    """63-bit non-negative grasp ids from ``(object_id, origin, index)``.

    ``id = splitmix64(blake2b(object_id, origin) ^ splitmix64(index)) >> 1``: stable across
    processes and platforms, independent of execution order.

    Parameters
    ----------
    object_id, origin : str
    index : array_like of int64, shape (M,)
        Sample indices (sampled grasps) or row indices (user grasps), >= 0.

    Returns
    -------
    numpy.ndarray of int64, shape (M,)
    """
    idx = np.asarray(index, dtype=np.int64).astype(np.uint64)
    h = stable_u64(object_id, origin)
    out = splitmix64(h ^ splitmix64(idx)) >> np.uint64(1)
    return out.astype(np.int64)
