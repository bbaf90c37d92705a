"""benchmarks/allocator.py: glibc keeps freed memory after
retain_freed_memory()."""

import os.path as osp
import platform
import subprocess
import sys

import pytest

BENCHMARKS = osp.join(osp.dirname(osp.dirname(osp.abspath(__file__))), "benchmarks")
sys.path.insert(0, BENCHMARKS)

from allocator import retain_freed_memory  # noqa: E402

# Minor page faults of refilling a 48 MiB tensor of the size of one just
# freed, before and after retain_freed_memory(), in a fresh process (the
# allocator's state depends on everything the process did before).
PROBE = """
import resource, sys, torch
sys.path.insert(0, sys.argv[1])
from allocator import retain_freed_memory
def refill(num_bytes=48 << 20):
    torch.ones(num_bytes // 4).sum()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    torch.ones(num_bytes // 4).sum()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
# the fewest faults of three refills each: once in a while glibc still maps a fresh block for the first
# refills after the setting, while without it every refill faults
default = min(refill() for _ in range(3))
applied = retain_freed_memory()
print(default, min(refill() for _ in range(3)), applied, resource.getpagesize())
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_freed_memory_is_reused_without_page_faults():
    out = subprocess.run(
        [sys.executable, "-c", PROBE, BENCHMARKS], check=True, capture_output=True, text=True
    ).stdout.split()
    default, retained, applied, page = int(out[0]), int(out[1]), out[2], int(out[3])
    pages = (48 << 20) // page
    # 48 MiB is beyond glibc's largest adaptive mmap threshold (32 MiB): by
    # default the block is mmapped and every refill faults its pages in
    assert default > pages // 2
    assert applied == "True"
    assert retained < pages // 20


@pytest.mark.parametrize("limit", [0, -1, 2**31, 1.5, True])
def test_bad_limit(limit):
    with pytest.raises(ValueError, match="limit must be an int"):
        retain_freed_memory(limit)
