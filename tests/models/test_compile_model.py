"""``torch.compile(model, dynamic=True)`` of the whole GoRela: the eager numbers, and a number of
compiled graphs that stops growing once the batch sizes have been seen."""

import pytest
import torch
from torch._dynamo.testing import CompileCounter
from torch_geometric.loader import DataLoader

from pyg_gorela.datasets import HighwaySim
from pyg_gorela.models import GoRela


@pytest.fixture(scope="module")
def batches(tmp_path_factory):
    ds = HighwaySim(
        str(tmp_path_factory.mktemp("hs")), "val", num_scenes=6, warmup_seconds=8.0, scenes_per_map=2, log=False
    )
    # batches of 2, 1 and 3 scenes: other numbers of agents, lane nodes and edges in each
    return [next(iter(DataLoader(ds[start:stop], batch_size=stop - start))) for start, stop in ((0, 2), (2, 3), (3, 6))]


def _frames_per_batch(counter, eager, compiled, batches, run):
    """Compares ``run(compiled, batch)`` with ``run(eager, batch)`` on each batch; the compiled
    graphs so far after each."""
    counts = []
    for batch in batches:
        for a, b in zip(run(eager, batch), run(compiled, batch)):
            torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-4)
        counts.append(counter.frame_count)
    return counts


def test_compiled_forward_matches_eager_and_stops_recompiling(batches):
    model = GoRela.from_pretrained("highway").eval()
    torch._dynamo.reset()
    counter = CompileCounter()
    compiled = torch.compile(model, backend=counter, dynamic=True)

    def forecast(m, batch):
        with torch.no_grad():
            out = m(batch)
        return out.trajectories, out.probabilities

    counts = _frames_per_batch(counter, model, compiled, batches, forecast)
    # at most one more, general compilation of each graph (a first batch's coincident sizes)
    assert counts[-1] <= 2 * counts[0], counts
    assert _frames_per_batch(counter, model, compiled, batches, forecast)[-1] == counts[-1]  # nothing new


def test_compiled_training_step_matches_eager(batches):
    model = GoRela.from_pretrained("highway").train()
    torch._dynamo.reset()
    counter = CompileCounter()
    compiled_loss = torch.compile(model.loss, backend=counter, dynamic=True)
    params = [p for p in model.parameters() if p.requires_grad]

    def step(loss_fn, batch):
        model.zero_grad(set_to_none=True)
        loss = loss_fn(batch)["total"]
        loss.backward()
        return [loss.detach()] + [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in params]

    # two sizes: the forward test covers the rest; tracing the backward is slow
    counts = _frames_per_batch(counter, model.loss, compiled_loss, batches[:2], step)
    assert counts[-1] <= 2 * counts[0], counts
