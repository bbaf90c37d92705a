"""Fixtures of the data tests (all built at test time; no files)."""

import pytest

from pyg_gorela.data.synthetic import crossing_map, crossing_tracks


@pytest.fixture
def cmap():
    return crossing_map()


@pytest.fixture
def tracks():
    return crossing_tracks()
