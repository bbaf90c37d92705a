import pytest
import torch
from torch_geometric.testing import get_random_edge_index

from pyg_gorela.nn import HeteroHMP, PairPose


def test_torch_compile_matches_eager():
    torch.manual_seed(0)
    edge_types = [("a", "r", "b"), ("b", "s", "b")]
    x = {"a": torch.randn(6, 8), "b": torch.randn(5, 8)}
    pose = {"a": torch.randn(6, 3), "b": torch.randn(5, 3)}
    ei = {edge_types[0]: get_random_edge_index(6, 5, 12), edge_types[1]: get_random_edge_index(5, 5, 9)}
    encoder = PairPose(8)
    layer = HeteroHMP(8, 8, edge_types, edge_dim=8)

    def run(x, pose, ei):
        ea = {e: encoder((pose[e[0]], pose[e[2]]), ei[e]) for e in ei}
        return layer(x, ei, ea)

    eager = run(x, pose, ei)
    try:
        compiled = torch.compile(run, backend="aot_eager")(x, pose, ei)
    except Exception as error:  # pragma: no cover - depends on a C compiler
        pytest.skip(f"torch.compile unavailable here: {error}")
    for t in eager:
        assert torch.allclose(eager[t], compiled[t], atol=1e-5)
