"""Counter-based random numbers: ``uniform(key, a, b)`` is a pure function of its integer arguments.

The simulator draws every random number this way (keyed by the map's seed, a vehicle or lane index, the
time step and a stream number) instead of from a stateful generator. Scenes therefore come out
byte-identical however the maps are batched together or split across worker processes.
"""
from __future__ import annotations

import numpy as np

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_G = np.uint64(0x9E3779B97F4A7C15)


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser (bijective on uint64); numpy wraps array arithmetic modulo 2**64."""
    x = x ^ (x >> np.uint64(30))
    x = x * _M1
    x = x ^ (x >> np.uint64(27))
    x = x * _M2
    return x ^ (x >> np.uint64(31))


def hash64(*parts) -> np.ndarray:
    """Hash integer arrays (broadcast together) into one uint64 array."""
    arrays = [np.asarray(p, dtype=np.int64).view(np.uint64) if np.ndim(p) else np.uint64(int(p) % 2 ** 64)
              for p in parts]
    shape = np.broadcast_shapes(*[np.shape(a) for a in arrays])
    h = np.zeros(shape if shape else (1,), dtype=np.uint64)  # arrays wrap modulo 2**64 without warnings
    for p in arrays:
        h = _mix(h * _G + p + _G)
    return h if shape else h[0]


def uniform(*parts) -> np.ndarray:
    """Uniform floats in ``[0, 1)`` (53-bit), one per broadcast element of the integer ``parts``."""
    return (hash64(*parts) >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def normal(*parts) -> np.ndarray:
    """Standard normal floats (Box-Muller on two hashed uniforms)."""
    u1 = uniform(*parts, 1)
    u2 = uniform(*parts, 2)
    return np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2.0 * np.pi * u2)
