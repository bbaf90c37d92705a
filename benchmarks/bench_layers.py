"""One graph layer on an Argoverse-2-sized heterogeneous graph: HeteroHMP vs
HeteroConv(GATv2Conv) vs HEATConv on ``to_homogeneous()``.

Prints median forward and forward+backward milliseconds and the ratios
HMP/GATv2 and HMP/HEAT, all measured in the same run::

    python benchmarks/bench_layers.py --threads 2

``--compile`` adds HMP and GATv2 under ``torch.compile`` (inductor, which
needs a C++ compiler; about a minute of compiling on 2 cores), checked
against their eager outputs and gradients before they are timed.
"""

import argparse

import torch
from torch_geometric.data import HeteroData
from torch_geometric.nn import GATv2Conv, HEATConv, HeteroConv

from pyg_gorela.nn import HeteroHMP

from bench_support import gemm_gmacs, interleaved_median_ms

# (relation, number of edges): 12,600 edges over 8 relations on 1,200 lane
# and 60 agent nodes, roughly an AV2 scene at 3 m spacing.
RELATIONS = {
    ("lane", "successor_1", "lane"): 1200,
    ("lane", "successor_2", "lane"): 1200,
    ("lane", "predecessor_1", "lane"): 1200,
    ("lane", "left", "lane"): 800,
    ("lane", "conflict", "lane"): 5200,
    ("agent", "to_agent", "agent"): 2880,
    ("agent", "to_lane", "lane"): 60,
    ("lane", "to_agent", "agent"): 60,
}
NUM_NODES = {"lane": 1200, "agent": 60}


def make_graph(channels: int, edge_dim: int, seed: int = 0) -> HeteroData:
    gen = torch.Generator().manual_seed(seed)
    data = HeteroData()
    for node_type, num in NUM_NODES.items():
        data[node_type].x = torch.randn(num, channels, generator=gen)
    for (src, rel, dst), num in RELATIONS.items():
        data[src, rel, dst].edge_index = torch.stack(
            [
                torch.randint(NUM_NODES[src], (num,), generator=gen),
                torch.randint(NUM_NODES[dst], (num,), generator=gen),
            ]
        )
        data[src, rel, dst].edge_attr = torch.randn(num, edge_dim, generator=gen)
    return data


def steps_of(run, params):
    """Forward (no grad) and forward+backward steps of one layer."""

    def forward():
        with torch.no_grad():
            run()

    def forward_backward():
        out = run()
        sum(o.sum() for o in out).backward()
        for p in params:
            p.grad = None

    return forward, forward_backward


def compiled(name, run, module):
    """``run`` under ``torch.compile``, after checking that its outputs and
    parameter gradients match the eager ones."""
    # one graph per destination type's relation count, with and without
    # autograd: more than dynamo's default of 8 recompiles
    torch._dynamo.config.recompile_limit = 64
    fast = torch.compile(lambda: list(run()))
    grads = []
    for fn in (run, fast):
        out = list(fn())
        sum(o.sum() for o in out).backward()
        grads.append((out, [p.grad for p in module.parameters()]))
        for p in module.parameters():
            p.grad = None
    (want, want_grad), (got, got_grad) = grads
    for a, b in zip(want + want_grad, got + got_grad):
        if not torch.allclose(a, b, rtol=1e-3, atol=1e-4):
            raise SystemExit(f"{name}: torch.compile differs from eager by {(a - b).abs().max().item():.2e}")
    return fast


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--channels", type=int, default=128)
    parser.add_argument("--edge-dim", type=int, default=128)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--compile", action="store_true", help="also time HMP and GATv2 under torch.compile")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    data = make_graph(args.channels, args.edge_dim)
    edge_types = list(RELATIONS)
    c, d = args.channels, args.edge_dim

    hmp = HeteroHMP(c, c, edge_types, edge_dim=d)
    gat = HeteroConv({e: GATv2Conv(c, c, edge_dim=d, add_self_loops=False) for e in edge_types}, aggr="max")
    homo = data.to_homogeneous()
    heat = HEATConv(
        c,
        c,
        num_node_types=len(NUM_NODES),
        num_edge_types=len(edge_types),
        edge_type_emb_dim=16,
        edge_dim=d,
        edge_attr_emb_dim=16,
        heads=1,
    )

    x_dict, ei_dict = data.x_dict, data.edge_index_dict
    ea_dict = data.edge_attr_dict
    runs = {
        "HeteroHMP (exact)": (lambda: hmp(x_dict, ei_dict, ea_dict).values(), hmp),
        "HeteroConv(GATv2Conv)": (lambda: gat(x_dict, ei_dict, edge_attr_dict=ea_dict).values(), gat),
        "HEATConv (homogeneous)": (
            lambda: [heat(homo.x, homo.edge_index, homo.node_type, homo.edge_type, homo.edge_attr)],
            heat,
        ),
    }
    if args.compile:
        compile_runs = {
            "HeteroHMP (exact)": runs["HeteroHMP (exact)"],
            "HeteroConv(GATv2Conv)": runs["HeteroConv(GATv2Conv)"],
        }
        for name, (run, module) in compile_runs.items():
            runs[f"{name} + torch.compile"] = (compiled(name, run, module), module)
    steps = [step for run, module in runs.values() for step in steps_of(run, list(module.parameters()))]
    medians = interleaved_median_ms(steps, args.warmup, args.repeats)
    rows = {name: (medians[2 * i], medians[2 * i + 1]) for i, name in enumerate(runs)}
    num_edges = sum(RELATIONS.values())
    print(
        f"graph: {sum(NUM_NODES.values())} nodes, {num_edges} edges, "
        f"{len(RELATIONS)} relations, hidden {c}, edge_dim {d}, "
        f"{args.threads} threads, median of {args.repeats} interleaved runs; "
        f"float32 GEMM speed {gemm_gmacs():.0f} GMAC/s"
    )
    print("| layer | forward ms | forward+backward ms |")
    print("|---|---:|---:|")
    for name, (fwd, fwd_bwd) in rows.items():
        print(f"| {name} | {fwd:.1f} | {fwd_bwd:.1f} |")
    pairs = [("HeteroHMP (exact)", "HeteroConv(GATv2Conv)"), ("HeteroHMP (exact)", "HEATConv (homogeneous)")]
    if args.compile:
        pairs += [
            ("HeteroHMP (exact) + torch.compile", peer)
            for peer in ("HeteroConv(GATv2Conv) + torch.compile", "HeteroConv(GATv2Conv)")
        ]
    for name, peer in pairs:
        (f, fb), (pf, pfb) = rows[name], rows[peer]
        label = "HMP" if name == "HeteroHMP (exact)" else "compiled HMP"
        print(f"| {label} / {peer} | {f / pf:.2f}x | {fb / pfb:.2f}x |")


if __name__ == "__main__":
    main()
