"""The one way graspforge derives randomness: from identity, never from execution order.

Every generator in the project is ``default_rng(SeedSequence(entropy, spawn_key=key))``, where
``entropy`` is a run or stage seed (an int, or a tuple of ints) and ``key`` names the work:
ints are used as they are, strings are hashed to 32 bits (:func:`graspforge.hashing.stable_u32`,
optionally under a ``namespace``). A unit of the DAG draws from ``rng(run_seed, stage, entry)``,
so its numbers depend only on the run seed, the stage and the entry: not on the worker count,
the batch it lands in or the order tasks run.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .hashing import stable_u32

__all__ = ["seed_sequence", "rng", "derive_seed", "check_seed", "child"]


def check_seed(seed) -> int:
    """``seed`` as a non-negative int; anything else raises ValueError."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _part(k, namespace: str | None) -> int:
    if isinstance(k, str):
        return stable_u32(namespace, k) if namespace else stable_u32(k)
    return int(k)


def seed_sequence(entropy: int | Sequence[int], *key: int | str,
                  namespace: str | None = None) -> np.random.SeedSequence:
    """``SeedSequence(entropy, spawn_key=key)``, strings in ``key`` hashed to 32 bits.

    Parameters
    ----------
    entropy : int or sequence of int
        The seed (non-negative); a sequence is used as a list of entropy words.
    *key : int or str
        What the numbers are for (stage, entry, fold, ...).
    namespace : str, optional
        Prefix of every string part's hash, so two modules naming a part alike draw apart.
    """
    ent = [check_seed(e) for e in entropy] if isinstance(entropy, (list, tuple)) else check_seed(entropy)
    return np.random.SeedSequence(ent, spawn_key=tuple(_part(k, namespace) for k in key))


def rng(entropy: int | Sequence[int], *key: int | str, namespace: str | None = None) -> np.random.Generator:
    """A PCG64 generator of :func:`seed_sequence` (``rng(s)`` equals ``default_rng(s)``)."""
    return np.random.default_rng(seed_sequence(entropy, *key, namespace=namespace))


def derive_seed(entropy: int | Sequence[int], *key: int | str, namespace: str | None = None) -> int:
    """A 32-bit int seed of :func:`seed_sequence` (for code that takes an int seed)."""
    return int(seed_sequence(entropy, *key, namespace=namespace).generate_state(1, np.uint32)[0])


def child(generator: np.random.Generator) -> np.random.Generator:
    """A generator of its own, spawned from ``generator``'s seed sequence: one step of a unit
    that must not shift the draws of another (the frames stage's support search after the
    render) gets it."""
    return np.random.Generator(np.random.PCG64(generator.bit_generator.seed_seq.spawn(1)[0]))
