"""What the HMP tests share (tests/nn and tests/models): a small heterogeneous graph and the paper's node
update written out with a layer's weights. Importable from any test: pytest puts this folder on sys.path
when it loads tests/conftest.py."""

import torch
from torch_geometric.data import HeteroData
from torch_geometric.testing import get_random_edge_index

EDGE_TYPES = [
    ("lane", "succ", "lane"),
    ("lane", "left", "lane"),
    ("agent", "to_lane", "lane"),
    ("lane", "to_agent", "agent"),
    ("agent", "to_agent", "agent"),
]


def reference_update(update, aggr, x):
    """The paper's update for one node, written out with its weights."""
    fused = (
        update.lin_fuse.weight @ torch.cat([aggr, update.lin_dst.weight @ x + update.lin_dst.bias])
        + update.lin_fuse.bias
    )
    if isinstance(update.norm, torch.nn.LayerNorm):
        fused = update.norm(fused)
    h = torch.relu(fused)
    prev = x if isinstance(update.lin_state, torch.nn.Identity) else update.lin_state.weight @ x
    return update.gru(h.unsqueeze(0), prev.unsqueeze(0))[0]


def make_scene(dtype=torch.float32, channels=(8, 6), seed=0):
    gen = torch.Generator().manual_seed(seed)
    data = HeteroData()
    for node_type, num, width in (("lane", 12, channels[0]), ("agent", 5, channels[1])):
        data[node_type].x = torch.randn(num, width, generator=gen, dtype=dtype)
        xy = (torch.rand(num, 2, generator=gen, dtype=dtype) - 0.5) * 60
        yaw = (torch.rand(num, 1, generator=gen, dtype=dtype) - 0.5) * 6
        data[node_type].pose = torch.cat([xy, yaw], -1)
    sizes = {"lane": 12, "agent": 5}
    for i, (src, rel, dst) in enumerate(EDGE_TYPES):
        data[src, rel, dst].edge_index = get_random_edge_index(sizes[src], sizes[dst], 14)
        data[src, rel, dst].edge_attr = torch.randn(14, 4, generator=gen, dtype=dtype)
    return data
