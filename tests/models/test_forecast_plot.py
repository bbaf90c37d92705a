"""plot_scene with a model's forecast: one scene of a batch, its framing and legible probability labels."""

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from pyg_gorela.data import AgentTracks, Lane, MapElements, build_lane_graph, build_scene_graph
from pyg_gorela.models import Forecast, GoRela

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from pyg_gorela.viz import MAX_FRAME_ASPECT, plot_scene  # noqa: E402


def straight_road_scene(num_agents=8, seed=0):
    """A 120 m straight two-lane road with ``num_agents`` vehicles driving along it at 10 m/s."""
    road = MapElements(
        [
            Lane(1, np.array([[0.0, -1.75], [120.0, -1.75]]), left_neighbor=2),
            Lane(2, np.array([[0.0, 1.75], [120.0, 1.75]]), right_neighbor=1),
        ]
    )
    rng = np.random.default_rng(seed)
    start = np.linspace(5.0, 100.0, num_agents)
    t = np.arange(-9, 1) * 0.1  # 1 s of history, t = 0 last
    y = np.where(np.arange(num_agents) % 2, 1.75, -1.75)
    pos = np.stack([start[:, None] + 10.0 * t, np.repeat(y[:, None], t.size, 1)], -1)
    pos += rng.normal(scale=0.01, size=pos.shape)
    future = np.stack([start[:, None] + 10.0 * np.arange(1, 31) * 0.1, np.repeat(y[:, None], 30, 1)], -1)
    tracks = AgentTracks(
        track_ids=[f"v{i}" for i in range(num_agents)],
        object_type=["vehicle"] * num_agents,
        history_position=pos,
        future_position=future,
    )
    return build_scene_graph(build_lane_graph(road, spacing=3.0), tracks)


def fan_forecast(scene, modes=6):
    """Six modes per agent fanning out ahead of it, nearly equally probable."""
    agent = scene["agent"]
    index = agent.predict.nonzero().view(-1)
    pose = agent.pose[index]
    spread = torch.linspace(-0.15, 0.15, modes)
    steps = torch.arange(1, 31) * 1.0
    direction = torch.stack([torch.cos(spread), torch.sin(spread)], -1)  # [K, 2]
    traj = pose[:, None, None, :2] + direction[None, :, None] * steps[None, None, :, None]
    prob = torch.softmax(torch.linspace(0.0, 0.1, modes).repeat(len(index), 1), -1)
    return Forecast(traj, prob, index)


def label_boxes(ax):
    ax.figure.canvas.draw()
    renderer = ax.figure.canvas.get_renderer()
    return [t.get_window_extent(renderer) for t in ax.texts]


def overlapping(boxes):
    return [(i, j) for i in range(len(boxes)) for j in range(i) if boxes[i].overlaps(boxes[j])]


def test_one_scene_of_a_batch_with_its_forecast(small):
    # What the user did by hand (batch, ptr, get_example) is split(); plot_scene takes its part.
    torch.manual_seed(0)
    scenes = [straight_road_scene(4, seed=s) for s in (0, 1)]
    batch = Batch.from_data_list([scene.clone() for scene in scenes])
    model = GoRela(**small).eval()
    with torch.no_grad():
        forecast = model(batch)
    with pytest.raises(ValueError, match=r"forecast.split\(batch\)\[i\]"):
        plot_scene(batch.get_example(1), forecast=forecast)
    part = forecast.split(batch)[1]
    ax = plot_scene(batch.get_example(1), forecast=part, figsize=(6, 2.5))
    assert tuple(ax.figure.get_size_inches()) == (6, 2.5)
    # each agent's modes start at the agent (scene-local indices)
    lines = [line for line in ax.lines if line.get_zorder() == 5]
    assert len(lines) == part.num_agents * part.num_modes
    starts = {tuple(np.round(line.get_xydata()[0], 4)) for line in lines}
    pose = batch.get_example(1)["agent"].pose[part.agent_index, :2].double().numpy()
    assert starts == {tuple(np.round(p, 4)) for p in pose}
    plt.close("all")


def test_a_long_road_is_framed_as_a_strip():
    scene = straight_road_scene()
    ax = plot_scene(scene, forecast=fan_forecast(scene))
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert 120 < x1 - x0 < 145  # the road and the forecasts beyond its end, with a margin
    assert (x1 - x0) / (y1 - y0) == pytest.approx(MAX_FRAME_ASPECT)  # not 120 x 120 m
    width, height = ax.figure.get_size_inches()
    assert width / height == pytest.approx(MAX_FRAME_ASPECT)
    # around one agent: its neighbourhood and its whole forecast, not the whole road
    forecast = fan_forecast(scene)
    ax = plot_scene(scene, forecast=forecast, agents=[0], radius=10.0)
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    ends = forecast.trajectories[0, :, -1].numpy()
    assert (x0 < ends[:, 0]).all() and (ends[:, 0] < x1).all() and (y0 < ends[:, 1]).all() and (ends[:, 1] < y1).all()
    assert x1 - x0 < 60 and (x1 - x0) / (y1 - y0) <= MAX_FRAME_ASPECT + 1e-9
    plt.close("all")


def test_probability_labels_do_not_overlap():
    scene = straight_road_scene()
    forecast = fan_forecast(scene)
    # every mode of every agent labelled: the 48 labels were an unreadable row; now none overlaps another
    ax = plot_scene(scene, forecast=forecast, probability_labels="all")
    boxes = label_boxes(ax)
    assert 8 <= len(boxes) < 48 and overlapping(boxes) == []
    # by default, with many agents: each agent's most probable mode at most
    ax = plot_scene(scene, forecast=forecast)
    best = {f"{p:.2f}" for p in forecast.probabilities.max(dim=1).values.tolist()}
    assert 0 < len(ax.texts) <= 8 and {t.get_text() for t in ax.texts} <= best
    assert overlapping(label_boxes(ax)) == []
    plt.close("all")


def test_selected_agents_get_their_modes_labelled():
    scene = straight_road_scene()
    forecast = fan_forecast(scene)
    ax = plot_scene(scene, forecast=forecast, agents=[3])
    lines = [line for line in ax.lines if line.get_zorder() == 5]
    assert len(lines) == forecast.num_modes  # only agent 3's forecasts
    ends = np.stack([line.get_xydata()[-1] for line in lines])
    for text in ax.texts:  # labels at agent 3's mode ends
        assert np.linalg.norm(ends - np.asarray(text.xy), axis=1).min() < 1e-6
    assert 1 <= len(ax.texts) <= forecast.num_modes and overlapping(label_boxes(ax)) == []
    selected = [p for p in ax.patches if p.get_facecolor()[:3] == matplotlib.colors.to_rgb("tab:orange")]
    assert len(selected) == 1  # highlighted
    plt.close("all")


def test_plot_scene_errors():
    scene = straight_road_scene()
    forecast = fan_forecast(scene)
    with pytest.raises(ValueError, match=r"'agents' names \[9\], which have no forecast"):
        plot_scene(scene, forecast=forecast, agents=[9])
    _, ax = plt.subplots()
    with pytest.raises(ValueError, match="pass it without 'ax'"):
        plot_scene(scene, ax=ax, figsize=(4, 4))
    with pytest.raises(ValueError, match="probability_labels"):
        plot_scene(scene, forecast=forecast, probability_labels="some")
    with pytest.raises(ValueError, match="either 'forecast' or 'forecasts'"):
        plot_scene(scene, forecast=forecast, forecasts=forecast.trajectories)
    far = Forecast(forecast.trajectories[:1], forecast.probabilities[:1], torch.tensor([20]))
    with pytest.raises(ValueError, match="names agent 20 but the scene has 8 agents"):
        plot_scene(scene, forecast=far)
    plt.close("all")
