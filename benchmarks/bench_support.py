"""What the benchmark scripts share (imported as ``bench_support``: the scripts run from this folder):
an interleaved timer and where the real Argoverse 2 data is."""
import os
import os.path as osp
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


def av2_scenario_dirs() -> List[str]:
    """The real AV2 scenario folders under ``$PYG_GORELA_AV2_DIR`` (default ``<repo>/../shared/data/av2``), sorted;
    empty when the folder is not there."""
    root = os.environ.get("PYG_GORELA_AV2_DIR",
                          osp.join(osp.dirname(osp.abspath(__file__)), "..", "..", "shared", "data", "av2"))
    if not osp.isdir(root):
        return []
    return [osp.join(root, d) for d in sorted(os.listdir(root)) if osp.isdir(osp.join(root, d))]
