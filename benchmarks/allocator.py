r"""A process-level allocator setting that makes CPU inference faster,
measured by bench_allocator.py. It lives with the benchmarks, not in the
library: it changes the whole process (glibc's heap) and cannot be undone,
and the environment variables named below do the same without code."""

import ctypes
import ctypes.util
import platform

__all__ = ["retain_freed_memory"]

_M_TRIM_THRESHOLD = -1  # glibc's <malloc.h>
_M_MMAP_THRESHOLD = -3


def retain_freed_memory(limit: int = 1 << 30) -> bool:
    r"""Keeps memory that tensors free inside the process (glibc's heap)
    instead of handing it back to the operating system, so the next forward
    reuses it without page faults.

    By default glibc serves large blocks with ``mmap`` and trims the heap
    whenever its free top exceeds a threshold it adapts on the fly. A
    GoRela forward allocates and frees several hundred MB of short-lived
    tensors, so every forward faults tens of MB of fresh pages back in: on
    the real AV2 scenario in float32 that is 10,700-13,900 page faults and
    24-34 ms of system time per forward (see docs/benchmarks.md). This sets
    ``M_MMAP_THRESHOLD`` and ``M_TRIM_THRESHOLD`` to ``limit`` (the same as
    ``MALLOC_MMAP_THRESHOLD_=limit MALLOC_TRIM_THRESHOLD_=limit`` in the
    environment), so blocks up to ``limit`` bytes come from the heap and
    freed memory stays mapped. The cost: the process keeps its peak memory
    (resident set) until it exits. It affects the whole process and cannot
    be undone.

    Args:
        limit (int, optional): Blocks up to this many bytes are served from
            the heap and freed memory up to this size is retained.
            (default: :obj:`1 << 30`, 1 GiB)

    Returns:
        bool: :obj:`True` if applied, :obj:`False` where the C library is
        not glibc (e.g. macOS, musl), where it does nothing.
    """
    if isinstance(limit, bool) or not isinstance(limit, int) or not 0 < limit < 2**31:
        raise ValueError(f"limit must be an int in [1, 2**31 - 1] bytes, got {limit!r}")
    if platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    # mallopt returns 1 on success
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, limit)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, limit))
