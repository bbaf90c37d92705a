"""Per-agent errors: their means are the metrics, the speed table's buckets, the two-level bootstrap."""

import numpy as np
import pytest
import torch
from torch_geometric.loader import DataLoader

from pyg_gorela.data.lane_graph import build_lane_graph
from pyg_gorela.data.scene_graph import build_scene_graph
from pyg_gorela.data.synthetic import crossing_map, crossing_tracks
from pyg_gorela.models import ConstantVelocity, ConstantVelocityAlongLane
from pyg_gorela.training.evaluation import (
    AgentErrors,
    agent_errors,
    bootstrap_difference,
    difference_table,
    evaluate,
    speed_table,
)


@pytest.fixture(scope="module")
def loader():
    lane_graph = build_lane_graph(crossing_map(), spacing=3.0)
    scenes = []
    for seed in range(6):
        data = build_scene_graph(lane_graph, crossing_tracks(seed=seed), scenario_id=f"s{seed}")
        data.source_file = f"rec{seed % 2}.xml"  # two recordings of three windows each
        scenes.append(data)
    return DataLoader(scenes, batch_size=4)


def test_means_are_the_metrics_and_agents_are_paired(loader):
    cv, lane = ConstantVelocity(30), ConstantVelocityAlongLane(30)
    a = agent_errors(cv, loader, along_cross_track=True)
    b = agent_errors(lane, loader, along_cross_track=True)
    ref = evaluate(cv, loader, along_cross_track=True)
    assert a.means() == pytest.approx(ref, rel=1e-12)
    assert len(a) == len(b) == ref["num_agents"]
    assert sorted(set(a.recording)) == ["rec0.xml", "rec1.xml"] and len(set(a.window)) == 6
    # the agents are those of the scenes in order: window, index in the scene, current speed
    first = next(iter(loader))
    n0 = int((first["agent"].predict & first["agent"].y_valid[:, -1]).view(-1)[: first["agent"].ptr[1]].sum())
    assert (a.window[:n0] == "s0").all() and a.window[n0] == "s1"
    data = loader.dataset[0]
    idx = a.agent[:n0]
    assert np.allclose(a.speed[:n0], data["agent"].velocity[idx].norm(dim=-1).double().numpy())
    # a round trip through JSON and a concatenation keep everything
    both = AgentErrors.concat([AgentErrors.from_dict(a.to_dict()), a.select(a.speed > 5)])
    assert len(both) == len(a) + int((a.speed > 5).sum()) and both.means()["minFDE_1"] > 0


def fake(diff_by_recording, windows=3, agents=4, seed=0, noise=0.0):
    """Errors of two models on ``agents`` agents in each of ``windows`` windows of each recording, the first
    model's ``minFDE_1`` larger by ``diff_by_recording[r]`` on recording ``r`` (plus Gaussian ``noise``)."""
    rng = np.random.default_rng(seed)
    n = len(diff_by_recording) * windows * agents
    rec = np.repeat([f"r{r}" for r in range(len(diff_by_recording))], windows * agents).astype(object)
    win = np.asarray(
        [f"{r}/{w // agents}" for r, w in zip(rec, np.tile(np.arange(windows * agents), len(diff_by_recording)))],
        dtype=object,
    )
    base = rng.uniform(1, 5, n)
    shift = np.repeat(np.asarray(diff_by_recording, dtype=float), windows * agents) + noise * rng.normal(size=n)
    speed = np.linspace(0, 30, n)

    def errors(values):
        return AgentErrors({"minFDE_1": values, "minADE_1": values / 2}, speed, rec, win, np.arange(n) % agents)

    return errors(base + shift), errors(base)


def test_bootstrap_resamples_recordings_then_windows():
    a, b = fake([0.7, 0.7, 0.7])
    assert bootstrap_difference(a, b, "minFDE_1") == pytest.approx((0.7, 0.7, 0.7))  # no spread, no width
    # +1 on one recording, -1 on the other: 0 on average; drawing the same recording twice (1 in 2) gives
    # +-1, so the interval spans [-1, 1]. Resampling windows within each recording alone would give 0.
    a, b = fake([1.0, -1.0])
    d, low, high = bootstrap_difference(a, b, "minFDE_1", level=0.9)
    assert d == pytest.approx(0.0) and low == pytest.approx(-1.0) and high == pytest.approx(1.0)
    # seeded; another seed moves a noisy interval
    a, b = fake([0.5, 1.0, 0.0, 2.0], seed=1, noise=0.3)
    assert bootstrap_difference(a, b, "minFDE_1") == bootstrap_difference(a, b, "minFDE_1")
    assert bootstrap_difference(a, b, "minFDE_1", seed=1) != bootstrap_difference(a, b, "minFDE_1")
    d, low, high = bootstrap_difference(a, b, "minFDE_1")
    assert d == pytest.approx((a.values["minFDE_1"] - b.values["minFDE_1"]).mean()) and -0.5 < low < d < high < 2.5
    table = difference_table({"m": a, "cv": b}, [("m", "cv")], ["minADE_1", "minFDE_1"])
    assert table.splitlines()[0] == "| difference (95 % interval) | minADE_1 | minFDE_1 |"
    d_ade, low_ade, high_ade = bootstrap_difference(a, b, "minADE_1")
    assert d_ade == pytest.approx(d / 2) and low_ade == pytest.approx(low / 2) and high_ade == pytest.approx(high / 2)
    row = f"| m - cv | {d_ade:+.2f} ({low_ade:+.2f} to {high_ade:+.2f}) | {d:+.2f} ({low:+.2f} to {high:+.2f}) |"
    assert table.splitlines()[2] == row


def test_bootstrap_needs_the_same_agents():
    a, b = fake([1.0, 0.0])
    with pytest.raises(ValueError, match="the two models were not evaluated on the same agents"):
        bootstrap_difference(a, b.select(b.speed < 10), "minFDE_1")
    with pytest.raises(ValueError, match="unknown metric 'MR_6'"):
        bootstrap_difference(a, b, "MR_6")


def test_speed_table_buckets_and_counts():
    a, b = fake([1.0, 0.0], windows=3, agents=4)  # 24 agents, speeds 0..30 m/s evenly
    table = speed_table({"m": a, "cv": b}).splitlines()
    assert table[0] == "| speed (m/s) | agents | m minADE_1 | m minFDE_1 | cv minADE_1 | cv minFDE_1 |"
    counts = [int(row.split("|")[2]) for row in table[2:-1]]
    expect = np.bincount(np.searchsorted([5, 10, 15, 20, 25], a.speed, side="right"), minlength=6)
    assert counts == expect.tolist() and sum(counts) == 24
    slow = a.speed < 5
    assert table[2].startswith(f"| 0-5 | {slow.sum()} | {a.values['minADE_1'][slow].mean():.2f} |")
    assert table[-2].startswith("| > 25 |")
    assert table[-1].startswith(f"| all | 24 | {a.values['minADE_1'].mean():.2f} |")
    # an empty bucket shows '-'
    few = speed_table({"m": a.select(a.speed < 12)}).splitlines()
    assert few[-2] == "| > 25 | 0 | - | - |"
    with pytest.raises(ValueError, match="'edges' must be increasing speeds > 0"):
        speed_table({"m": a}, edges=(10, 5))


def test_agent_errors_needs_ground_truth(loader):
    data = loader.dataset[0].clone()
    del data["agent"].y
    with pytest.raises(ValueError, match="the batch has no ground truth"):
        agent_errors(ConstantVelocity(30), [data])
    assert torch.is_tensor(loader.dataset[0]["agent"].y)


def test_agent_errors_needs_the_current_velocity(loader):
    data = loader.dataset[0].clone()
    del data["agent"].velocity
    with pytest.raises(ValueError, match=r"the scenes have no data\['agent'\].velocity \(each agent's current speed\)"):
        agent_errors(ConstantVelocity(30), [data])
