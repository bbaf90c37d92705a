"""HMPConv and PairPose inside your own heterogeneous GNN.

A user's model on PyG's ``FakeHeteroDataset`` (no download): random poses are
attached to every node, :class:`~pyg_gorela.nn.PairPose` turns them into
viewpoint-invariant edge embeddings, and a stock
:class:`torch_geometric.nn.HeteroConv` runs :class:`~pyg_gorela.nn.HMPConv`
on every relation next to a stock ``SAGEConv``. Trained for a few steps on
node classification::

    python examples/compose_hetero.py --steps 20
"""

import argparse
import math
import random

import torch
from torch_geometric.datasets import FakeHeteroDataset
from torch_geometric.nn import HeteroConv, Linear, SAGEConv

from pyg_gorela.nn import HMPConv, PairPose

NUM_CLASSES = 4


def add_random_poses(data, seed=0):
    gen = torch.Generator().manual_seed(seed)
    for store in data.node_stores:
        num = store.num_nodes
        xy = torch.rand(num, 2, generator=gen) * 100.0
        yaw = (torch.rand(num, 1, generator=gen) * 2 - 1) * math.pi
        store.pose = torch.cat([xy, yaw], dim=-1)
    return data


class MyHeteroGNN(torch.nn.Module):
    """Two HeteroConv rounds; the first edge type uses SAGEConv, the rest
    HMPConv with PairPose edge embeddings."""

    def __init__(self, metadata, in_channels, hidden, out_channels, target):
        super().__init__()
        node_types, edge_types = metadata
        self.target = target
        self.sage_edge = edge_types[0]
        self.proj = torch.nn.ModuleDict({t: Linear(in_channels[t], hidden) for t in node_types})
        self.pair_pose = PairPose(hidden)
        self.convs = torch.nn.ModuleList()
        for _ in range(2):
            convs = {e: HMPConv(hidden, hidden, edge_dim=hidden) for e in edge_types}
            convs[self.sage_edge] = SAGEConv(hidden, hidden)
            self.convs.append(HeteroConv(convs, aggr="max"))
        self.head = Linear(hidden, out_channels)

    def forward(self, x_dict, pose_dict, edge_index_dict):
        x_dict = {t: self.proj[t](x) for t, x in x_dict.items()}
        # One PairPose embedding per edge, shared by both rounds.
        edge_attr = {
            e: self.pair_pose((pose_dict[e[0]], pose_dict[e[2]]), ei)
            for e, ei in edge_index_dict.items()
            if e != self.sage_edge
        }
        for conv in self.convs:
            out = conv(x_dict, edge_index_dict, edge_attr_dict=edge_attr)
            x_dict = {**x_dict, **out}  # types without incoming edges keep x
        return self.head(x_dict[self.target])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--hidden", type=int, default=32)
    args = parser.parse_args(argv)
    random.seed(0)  # FakeHeteroDataset draws its edge types with `random`
    torch.manual_seed(0)
    dataset = FakeHeteroDataset(
        num_graphs=1, num_node_types=3, num_edge_types=6, avg_num_nodes=60, num_classes=NUM_CLASSES
    )
    data = add_random_poses(dataset[0])
    target = data.node_types[0]
    model = MyHeteroGNN(
        data.metadata(), {t: data[t].x.size(-1) for t in data.node_types}, args.hidden, NUM_CLASSES, target
    )
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    pose_dict = {t: data[t].pose for t in data.node_types}
    for step in range(1, args.steps + 1):
        optimizer.zero_grad()
        logits = model(data.x_dict, pose_dict, data.edge_index_dict)
        loss = torch.nn.functional.cross_entropy(logits, data[target].y)
        loss.backward()
        optimizer.step()
        if step == 1 or step % 5 == 0:
            acc = (logits.argmax(-1) == data[target].y).float().mean()
            print(f"step {step:3d}  loss {loss.item():.4f}  train acc {acc.item():.2f}")
    return loss.item()


if __name__ == "__main__":
    main()
