"""Random streams derived from one root seed with :class:`numpy.random.SeedSequence`.

The stream of a run depends only on (its stage, its parameters, its seed), never on the
order in which jobs run: the parameters enter through a SHA-256 digest of their canonical
JSON, which becomes the ``spawn_key`` of the seed sequence.
"""

from __future__ import annotations

import hashlib

import numpy as np

__all__ = ["stream", "key_of"]


def key_of(*parts) -> tuple[int, ...]:
    """A stable tuple of 32-bit words from arbitrary text parts (sha256)."""
    digest = hashlib.sha256("\x1f".join(map(str, parts)).encode()).digest()
    return tuple(int.from_bytes(digest[i:i + 4], "little") for i in range(0, 16, 4))


def stream(seed: int, stage: str, params_json: str = "") -> np.random.Generator:
    """Generator for one stage ("init", "homeostasis", "reconstruction", ...) of a run.

    ``seed`` is the root (replicate) seed; ``params_json`` the canonical JSON of the
    parameters that define the run (``Params.to_json()``)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    seq = np.random.SeedSequence(entropy=int(seed), spawn_key=key_of(stage, params_json))
    return np.random.Generator(np.random.PCG64(seq))
