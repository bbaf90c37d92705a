"""The small synthetic crossing scene the model tests share."""

import pytest

from pyg_gorela.data import build_lane_graph, build_scene_graph
from pyg_gorela.data.synthetic import crossing_map, crossing_tracks


@pytest.fixture(scope="module")
def lane_graph():
    return build_lane_graph(crossing_map(), spacing=3.0)


@pytest.fixture(scope="module")
def scene(lane_graph):
    return build_scene_graph(lane_graph, crossing_tracks(num_history=20, num_future=30))


@pytest.fixture(scope="module")
def other_scene(lane_graph):
    """A second scene on the same map, for batches."""
    return build_scene_graph(lane_graph, crossing_tracks(20, 30, seed=3))


@pytest.fixture(scope="session")
def small():
    """Keyword arguments of a GoRela small enough for the model tests: two
    layers a stack, hidden 32, 30 future steps (the crossing scene's)."""
    return dict(hidden_channels=32, num_future_steps=30, num_lane_layers=2, num_scene_layers=2, num_decoder_layers=2)
