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
    """splitmix64 finaliser (bijective on uint64); numpy wraps array arithmetic modulo 2**64. Works in place
    on ``x`` when it is an array (the hash owns its buffers)."""
    if not isinstance(x, np.ndarray) or x.ndim == 0:
        x = np.atleast_1d(np.asarray(x, dtype=np.uint64)).copy()
    x ^= x >> _S30
    x *= _M1
    x ^= x >> _S27
    x *= _M2
    x ^= x >> _S31
    return x


_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)


def hash64(*parts) -> np.ndarray:
    """Hash integer arrays (broadcast together) into one uint64 array."""
    arrays = [np.asarray(p, dtype=np.int64).view(np.uint64) if np.ndim(p) else np.uint64(int(p) % 2**64) for p in parts]
    shape = np.broadcast_shapes(*[np.shape(a) for a in arrays])
    out_shape = shape if shape else (1,)
    # the first round on h = 0 is mix(p + G): skip the multiplication by zero (same bits)
    h = np.empty(out_shape, dtype=np.uint64)
    np.add(arrays[0], _G, out=h, casting="unsafe")
    h = _mix(h)
    for p in arrays[1:]:
        h *= _G
        h += p
        h += _G
        h = _mix(h)
    return h if shape else h[0]


def uniform(*parts) -> np.ndarray:
    """Uniform floats in ``[0, 1)`` (53-bit), one per broadcast element of the integer ``parts``."""
    return (hash64(*parts) >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def normal(*parts) -> np.ndarray:
    """Standard normal floats (Box-Muller on two hashed uniforms)."""
    u1 = uniform(*parts, 1)
    u2 = uniform(*parts, 2)
    return np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2.0 * np.pi * u2)
