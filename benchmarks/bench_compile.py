"""GoRela's forward, eager against ``torch.compile(model, dynamic=True)``, on HighwaySim batches of several
sizes: the compile time, the check that both give the same forecasts, then both timed interleaved (one pass
over the batches each, in turn), with the ratio's 90 % interval::

    python benchmarks/bench_compile.py --threads 2 --repeats 9

The model is the shipped ``GoRela.from_pretrained("highway")`` (the main job's). ``--backend`` picks the
compiler (``inductor``, the default, needs a C++ compiler). The training step's counterpart is
``bench_training.py --trees . .@compile=1``.
"""

import argparse
import statistics
import tempfile
import time

import torch
from torch_geometric.loader import DataLoader

from bench_support import gemm_gmacs, interleaved_times_ms, paired_ratio_interval

from pyg_gorela.datasets import HighwaySim
from pyg_gorela.models import GoRela


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[8, 4, 8, 2])
    parser.add_argument("--backend", default="inductor")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as root:
        ds = HighwaySim(root, "val", num_scenes=sum(args.batch_sizes), log=False)
        starts = [sum(args.batch_sizes[:i]) for i in range(len(args.batch_sizes))]
        batches = [next(iter(DataLoader(ds[s : s + n], batch_size=n))) for s, n in zip(starts, args.batch_sizes)]
    model = GoRela.from_pretrained("highway").eval()
    compiled = torch.compile(model, dynamic=True, backend=args.backend)

    def run(m):
        with torch.no_grad():
            return [m(b) for b in batches]

    start = time.perf_counter()
    fast = run(compiled)  # compiles (the graphs of every new size; later batches reuse them)
    compile_s = time.perf_counter() - start
    for e, c in zip(run(model), fast):
        torch.testing.assert_close(c.trajectories, e.trajectories, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(c.probabilities, e.probabilities, atol=1e-5, rtol=1e-4)
    gmacs = gemm_gmacs()
    eager_ms, compiled_ms = interleaved_times_ms([lambda: run(model), lambda: run(compiled)], 1, args.repeats)
    ratio, low, high = paired_ratio_interval(compiled_ms, eager_ms)
    scenes = sum(args.batch_sizes)
    print(
        f"torch {torch.__version__}, {args.threads} threads, backend {args.backend}, GEMM {gmacs:.1f} GMAC/s; "
        f"{len(batches)} batches of {args.batch_sizes} HighwaySim scenes, {args.repeats} interleaved rounds\n"
    )
    print("| forward | ms per scene (median) | compiled / eager (90 % interval) |")
    print("|---|---:|---:|")
    print(f"| eager | {statistics.median(eager_ms) / scenes:.1f} | |")
    print(
        f"| `torch.compile(model, dynamic=True)` | {statistics.median(compiled_ms) / scenes:.1f} | "
        f"{ratio:.2f}x ({low:.2f}-{high:.2f}x) |"
    )
    print(f"\nfirst pass (compiling): {compile_s:.0f} s")


if __name__ == "__main__":
    main()
