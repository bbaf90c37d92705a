import math

import numpy as np
import pytest

from pyg_gorela.data import DEFAULT_BOX_SIZE, OBJECT_TYPES, default_box_size


def test_types_and_shapes(tracks):
    tracks.validate()
    assert tracks.num_agents == 4 and tracks.num_history == 20
    assert tracks.history_position.dtype == np.float64 and tracks.history_observed.dtype == bool
    assert tracks.object_type.dtype == np.int64


def test_default_box_sizes():
    assert set(DEFAULT_BOX_SIZE) == set(OBJECT_TYPES)
    sizes = default_box_size(np.array([OBJECT_TYPES.index("bus"), OBJECT_TYPES.index("pedestrian")]))
    assert sizes.shape == (2, 2) and sizes[0, 0] > sizes[1, 0] > 0


def test_nan_at_unobserved_steps_is_fine(tracks):
    assert np.isnan(tracks.history_position[1, 0]).all() and not tracks.history_observed[1, 0]
    tracks.validate()


@pytest.mark.parametrize(
    "bad, match",
    [
        (lambda t: t.history_position.__setitem__((2, 3, 0), np.nan), "'history_position' has NaN.*'c'"),
        (lambda t: t.history_yaw.__setitem__((0, 4), np.inf), "'history_yaw' has NaN.*'a'"),
        (lambda t: setattr(t, "history_yaw", t.history_yaw[:, :5]), "'history_yaw' must have shape"),
        (lambda t: setattr(t, "size", -t.size), "'size' must be finite and positive"),
        (lambda t: setattr(t, "object_type", np.array([0, 1, 2, 99])), "'object_type'"),
        (lambda t: t.future_position.__setitem__((0, 2, 1), np.nan), "'future_position' has NaN.*'a'"),
        (lambda t: setattr(t, "track_ids", ["a", "a", "b", "c"]), "duplicate"),
        (lambda t: setattr(t, "history_dt", 0.0), "'history_dt'"),
    ],
)
def test_validate_names_the_problem(tracks, bad, match):
    bad(tracks)
    with pytest.raises(ValueError, match=match):
        tracks.validate()


def test_no_agents_rejected(tracks):
    with pytest.raises(ValueError, match="no agents"):
        tracks.select(np.zeros(4, dtype=bool)).validate()


def test_select_and_transform(tracks):
    sub = tracks.select(np.array([2, 0]))
    assert sub.track_ids == ["c", "a"]
    np.testing.assert_array_equal(sub.history_position[1], tracks.history_position[0])
    moved = tracks.transform(math.pi / 2, (100.0, 0.0))
    obs = tracks.history_observed
    np.testing.assert_allclose(moved.history_position[0, -1], [100 + 1.75, -40.0], atol=0.1)
    np.testing.assert_allclose(
        np.linalg.norm(moved.history_velocity[obs], axis=-1), np.linalg.norm(tracks.history_velocity[obs], axis=-1)
    )
    assert moved.future_position is not None and moved.track_ids == tracks.track_ids
