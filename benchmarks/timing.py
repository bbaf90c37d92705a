"""Timing shared by the benchmark scripts (imported as ``timing``: the scripts run from this folder)."""
import statistics
import time
from typing import Callable, List, Sequence


def interleaved_median_ms(fns: Sequence[Callable[[], object]], warmup: int, repeats: int) -> List[float]:
    """Median milliseconds of each callable, timed round-robin (every callable once, then again) so that a
    change of machine load affects all peers alike and their ratios stay meaningful."""
    for _ in range(warmup):
        for fn in fns:
            fn()
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, bucket in zip(fns, times):
            start = time.perf_counter()
            fn()
            bucket.append(time.perf_counter() - start)
    return [1e3 * statistics.median(bucket) for bucket in times]
