"""Full-model inference latency with glibc's default allocator settings
versus :func:`allocator.retain_freed_memory` (this folder).

The setting is process-wide and cannot be undone, so the two are measured in
separate child processes, alternated (default, retained, default, ...) so
that a drift of the machine's speed affects both alike. Each child times the
rows below interleaved (GoRela hidden 128, 2 threads)
on the AV2-sized scenes of ``bench_runtime_scaling.py``, then counts the
page faults of three more forwards of each row; the table gives the median
over the children of each kind and the ratio. Run::

    python benchmarks/bench_allocator.py --pairs 5
"""

import argparse
import copy
import json
import os
import resource
import statistics
import subprocess
import sys

import torch

from bench_runtime_scaling import latency_scenes
from bench_support import interleaved_median_ms


def child(args) -> None:
    from pyg_gorela.models import GoRela
    from allocator import retain_freed_memory

    if args.retain and not retain_freed_memory():
        raise SystemExit("retain_freed_memory() needs glibc")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    scenes = latency_scenes()
    faithful = GoRela(hidden_channels=128).eval()
    model = GoRela(hidden_channels=128, decoder_reach=6.0).eval()
    model.load_state_dict(faithful.state_dict())
    low = copy.deepcopy(model).to(torch.bfloat16)
    rows = []
    with torch.no_grad():
        for name, scene in scenes.items():
            cache = model.cache_map(scene)
            low_cache = low.cache_map(scene)
            rows += [
                (name, "faithful decoder", lambda s=scene: faithful(s)),
                (name, "decoder_reach=6", lambda s=scene: model(s)),
                (name, "decoder_reach=6 + map cache", lambda s=scene, c=cache: model(s, cache=c)),
                (name, "decoder_reach=6, bfloat16 + map cache", lambda s=scene, c=low_cache: low(s, cache=c)),
            ]
        ms = interleaved_median_ms([r[2] for r in rows], 2, args.repeats)
        faults = [page_faults(r[2]) for r in rows]
    print(json.dumps([[r[0], r[1], t, f] for r, t, f in zip(rows, ms, faults)]))


def page_faults(forward, runs: int = 3) -> float:
    """Minor page faults of the process per call of ``forward``."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(runs):
        forward()
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / runs


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--retain", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args)
    cmd = [
        sys.executable,
        os.path.abspath(__file__),
        "--child",
        "--threads",
        str(args.threads),
        "--repeats",
        str(args.repeats),
    ]
    results = {False: [], True: []}
    for _ in range(args.pairs):
        for retain in (False, True):
            out = subprocess.run(cmd + (["--retain"] if retain else []), check=True, capture_output=True, text=True)
            results[retain].append(json.loads(out.stdout.splitlines()[-1]))
    print(
        f"{args.pairs} child processes of each kind, alternated; "
        f"{args.threads} threads, median of {args.repeats} per child"
    )
    print(
        "| scene | model | ms, default | ms, retain_freed_memory() | "
        "ratio | page faults per forward, default / retained |"
    )
    print("|---|---|---:|---:|---:|---:|")
    for i, (scene, label, _, _) in enumerate(results[False][0]):
        default, retained = (statistics.median(r[i][2] for r in results[k]) for k in (False, True))
        faults = [statistics.median(r[i][3] for r in results[k]) for k in (False, True)]
        print(
            f"| {scene} | {label} | {default:.1f} | {retained:.1f} | "
            f"{retained / default:.2f}x | {faults[0]:,.0f} / "
            f"{faults[1]:,.0f} |"
        )


if __name__ == "__main__":
    main()
