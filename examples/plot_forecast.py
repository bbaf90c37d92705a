"""Plot one scene of a batch with its forecast: `Forecast.split` and `plot_scene(forecast=...)`.

Simulates a few HighwaySim scenes, forecasts them as one batch, and draws one scene twice: whole, with every
agent's forecast (the most probable mode labelled), and around one agent, with all its modes labelled. The model
is a `gorela train` checkpoint, or (by default) a small GoRela fitted to these scenes for `--steps` steps, which
shows the plotting, not what a trained model forecasts.

    python examples/plot_forecast.py                                   # writes docs/img/plot_scene.png
    python examples/plot_forecast.py --checkpoint runs/gorela/checkpoints/last.ckpt --out forecast.png
"""

import argparse
import os
import os.path as osp
import time
from typing import List, Optional

import torch
from torch_geometric.data import Batch

from pyg_gorela.data import build_lane_graph, build_scene_graph
from pyg_gorela.models import GoRela
from pyg_gorela.sim import SceneProtocol, generate_highway_map, simulate_scenes

DEFAULT_OUT = osp.join(osp.dirname(osp.abspath(__file__)), "..", "docs", "img", "plot_scene.png")


def highway_batch(map_seed: int, num_scenes: int) -> Batch:
    """``num_scenes`` HighwaySim scenes of one map (10 m lane spacing, the dataset's), as one batch."""
    highway = generate_highway_map(map_seed)
    lane_graph = build_lane_graph(highway.to_map_elements(), spacing=10.0)
    sims = simulate_scenes([highway], [map_seed], SceneProtocol(scenes_per_map=num_scenes))
    return Batch.from_data_list([build_scene_graph(lane_graph, s.tracks) for s in sims])


def fitted_model(batch: Batch, steps: int, seed: int) -> GoRela:
    """A small GoRela (width 16, one layer a stage, the decoder on the lane nodes reachable in 6 s) trained on
    ``batch`` alone for ``steps`` Adam steps."""
    torch.manual_seed(seed)
    model = GoRela(
        hidden_channels=16,
        num_lane_layers=1,
        num_scene_layers=1,
        num_decoder_layers=1,
        num_future_steps=batch["agent"].y.size(1),
        decoder_reach=6.0,
    )
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    start = time.perf_counter()
    for step in range(steps):
        loss = model.loss(batch)["total"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 50 == 0 or step == steps - 1:
            print(f"step {step}: loss {loss.item():.3f} ({time.perf_counter() - start:.0f} s)")
    return model.eval()


def main(argv: Optional[List[str]] = None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", help="a `gorela train` checkpoint (default: a small GoRela fitted here)")
    p.add_argument("--steps", type=int, default=300, help="fitting steps without a checkpoint (default: 300)")
    p.add_argument("--map-seed", type=int, default=7, help="HighwaySim map seed (default: 7)")
    p.add_argument("--scenes", type=int, default=2, help="scenes in the batch (default: 2)")
    p.add_argument("--scene", type=int, default=1, help="which scene of the batch to draw (default: 1)")
    p.add_argument("--out", default=DEFAULT_OUT, help="the PNG to write (default: docs/img/plot_scene.png)")
    p.add_argument("--dpi", type=int, default=72)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1: small graphs)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pyg_gorela.viz import plot_scene

    batch = highway_batch(args.map_seed, args.scenes)
    if args.checkpoint:
        from pyg_gorela.training.evaluate_checkpoint import load_checkpoint

        model = load_checkpoint(args.checkpoint).model.eval()
    else:
        model = fitted_model(batch, args.steps, seed=0)
    with torch.no_grad():
        forecast = model(batch)  # agent indices over the whole batch
    scene = batch.get_example(args.scene)
    part = forecast.split(batch)[args.scene]  # the same agents, indices within the scene
    agent = int(scene["agent"].focal.nonzero()[0, 0])

    fig, (whole, zoom) = plt.subplots(2, 1, figsize=(9, 7.5), layout="constrained")
    plot_scene(scene, forecast=part, ax=whole, title="every agent's forecast, the most probable mode labelled")
    plot_scene(
        scene, forecast=part, agents=[agent], radius=60.0, ax=zoom, legend=False, title=f"agent {agent}: all modes"
    )
    os.makedirs(osp.dirname(osp.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=args.dpi)
    plt.close(fig)
    print(f"wrote {args.out} ({osp.getsize(args.out) / 1024:.0f} KB)")
    return args.out


if __name__ == "__main__":
    main()
