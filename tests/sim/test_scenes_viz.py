import sys

import numpy as np
import pytest

from pyg_gorela.sim import SceneProtocol, generate_highway_map, simulate_scenes


def test_protocol_steps_and_errors():
    st = SceneProtocol().steps(0.1)
    assert (st["num_history"], st["history_stride"], st["num_future"], st["future_stride"]) == (5, 1, 12, 5)
    with pytest.raises(ValueError, match="history_seconds"):
        SceneProtocol(history_seconds=5.0, warmup_seconds=2.0).steps(0.1)
    with pytest.raises(ValueError, match="future_dt"):
        SceneProtocol(future_dt=0.25).steps(0.1)
    with pytest.raises(ValueError, match="scenes_per_map"):
        SceneProtocol(scenes_per_map=0).steps(0.1)
    with pytest.raises(ValueError, match="future_seconds"):
        SceneProtocol(future_seconds=-1.0).steps(0.1)


@pytest.fixture(scope="module")
def scenes():
    maps = [generate_highway_map(s) for s in (2, 3)]
    return simulate_scenes(maps, [5, 6], SceneProtocol(warmup_seconds=8.0, scenes_per_map=2))


def test_scene_tracks(scenes):
    assert len(scenes) == 4
    for sc in scenes:
        t = sc.tracks
        t.validate()
        assert t.predict.all() and t.focal.sum() == 1
        assert t.history_position.shape[1] == 5 and t.future_position.shape[1] == 12
        assert t.history_dt == pytest.approx(0.1) and t.future_dt == pytest.approx(0.5)
        cur = t.history_position[:, -1]
        # first future step is 0.5 s ahead: displacement ~ speed * 0.5 s
        speed = np.linalg.norm(t.history_velocity[:, -1], axis=1)
        ok = t.future_valid[:, 0]
        step = np.linalg.norm(t.future_position[ok, 0] - cur[ok], axis=1)
        assert np.abs(step - 0.5 * speed[ok]).max() < 2.5
        assert sc.stats["num_agents"] == t.num_agents


def test_plot_scene(scenes):
    import matplotlib

    matplotlib.use("Agg")
    from pyg_gorela.data import build_lane_graph, build_scene_graph
    from pyg_gorela.viz import plot_scene

    maps = [generate_highway_map(2)]
    data = build_scene_graph(build_lane_graph(maps[0].to_map_elements(), spacing=10.0), scenes[0].tracks)
    a = data["agent"].num_nodes
    fc = data["agent"].y[:2, None].repeat(1, 3, 1, 1)
    ax = plot_scene(data, forecasts=fc, probabilities=np.full((2, 3), 1 / 3), forecast_agents=[0, 1])
    assert len(ax.patches) == a  # one box per agent
    assert len(ax.lines) >= a + 6  # histories, futures and the six forecasts
    with pytest.raises(ValueError, match="forecasts"):
        plot_scene(data, forecasts=fc[0])
    with pytest.raises(ValueError, match="probabilities"):
        plot_scene(data, forecasts=fc, probabilities=np.ones((2, 2)), forecast_agents=[0, 1])


def test_viz_without_matplotlib(monkeypatch):
    from pyg_gorela import viz

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "matplotlib.pyplot", None)
    with pytest.raises(ImportError, match=r"pip install pyg-gorela\[viz\]"):
        viz.plot_scene(object())
