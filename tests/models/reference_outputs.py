"""Builds the stored reference of tests/models/test_reference_outputs.py:
forecasts, losses and gradients of GoRela and its ablations M1-M4 on a
small deterministic batch, in float64.

The reference pins the model's numbers while its code is restructured: a
refactoring that keeps them equal to 1e-10 changed no behaviour. Regenerate
it (only when a change of the numbers is intended) with::

    python tests/models/reference_outputs.py
"""

import hashlib
import os.path as osp
from typing import Dict

import torch
from torch_geometric.data import Batch

from pyg_gorela.data import build_lane_graph, build_scene_graph
from pyg_gorela.data.synthetic import crossing_map, crossing_tracks
from pyg_gorela.models import GoRela

PATH = osp.join(osp.dirname(osp.abspath(__file__)), "reference_outputs.pt")
SMALL = dict(hidden_channels=16, num_future_steps=30, num_lane_layers=2, num_scene_layers=2, num_decoder_layers=2)
# name -> (GoRela.variant name, config overrides, use a MapCache)
CASES = {
    "gorela": ("gorela", {}, False),
    "gorela_radius": ("gorela", {"decoder_radius": 12.0}, False),
    "gorela_reach": ("gorela", {"decoder_reach": 3.0}, False),
    "gorela_cached": ("gorela", {}, True),
    "m1": ("m1", {}, False),
    "m2": ("m2", {}, False),
    "m3": ("m3", {}, False),
    "m4": ("m4", {}, False),
}
# One fixed random direction per parameter: the gradient's projection on it
# checks every entry of every gradient in one number per parameter.
PROBE_SEED = 1234


def reference_batch() -> Batch:
    """Two crossing scenes on one map, every float in float64."""
    lane_graph = build_lane_graph(crossing_map(), spacing=3.0)
    scenes = [build_scene_graph(lane_graph, crossing_tracks(20, 30, seed=s)) for s in (0, 3)]
    batch = Batch.from_data_list(scenes)
    return batch.apply(lambda t: t.double() if t.is_floating_point() else t)


def reference_outputs(name: str, batch: Batch) -> Dict[str, object]:
    """Forecast, loss parts and gradient probes of one case."""
    variant, overrides, cached = CASES[name]
    torch.manual_seed(0)
    model = GoRela.variant(variant, **SMALL, **overrides).double()
    with torch.no_grad():
        cache = model.cache_map(batch) if cached else None
        forecast = model.eval()(batch, cache=cache)
    model.train()
    losses = model.loss(batch)
    model.zero_grad()
    losses["total"].backward()
    generator = torch.Generator().manual_seed(PROBE_SEED)
    names, probes = [], []
    for param_name, param in model.named_parameters():
        direction = torch.randn(param.shape, generator=generator, dtype=param.dtype)
        grad = param.grad if param.grad is not None else torch.zeros_like(param)
        names.append(param_name)
        probes.append((grad * direction).sum().detach())
    return {
        "trajectories": forecast.trajectories.detach().clone(),
        "probabilities": forecast.probabilities.detach().clone(),
        "losses": {k: v.detach().clone() for k, v in losses.items()},
        # the parameters' names and order, as a digest (the list is large)
        "parameter_names": hashlib.sha1("\n".join(names).encode()).hexdigest(),
        "grad_probes": torch.stack(probes),
    }


def main() -> None:
    batch = reference_batch()
    torch.save({name: reference_outputs(name, batch) for name in CASES}, PATH)
    print(f"wrote {PATH}")


if __name__ == "__main__":
    main()
