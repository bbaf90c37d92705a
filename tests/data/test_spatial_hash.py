import numpy as np
import pytest

from pyg_gorela.data.spatial import nearest, radius_pairs


@pytest.mark.parametrize("offset", [0.0, 8000.0])
def test_radius_pairs_matches_brute_force(offset):
    rng = np.random.default_rng(1)
    q = rng.uniform(-50, 50, (300, 2)) + offset
    p = np.concatenate([rng.uniform(-50, 50, (400, 2)), np.round(rng.uniform(-50, 50, (50, 2)) / 2.5) * 2.5]) + offset
    qi, pi, d = radius_pairs(q, p, 2.5)
    dd = np.linalg.norm(q[:, None] - p[None], axis=-1)
    want = np.argwhere(dd < 2.5)
    np.testing.assert_array_equal(np.stack([qi, pi], 1), want)
    np.testing.assert_allclose(d, dd[qi, pi])


def test_radius_pairs_empty_and_bad_radius():
    assert len(radius_pairs(np.zeros((0, 2)), np.zeros((3, 2)), 1.0)[0]) == 0
    with pytest.raises(ValueError, match="'r'"):
        radius_pairs(np.zeros((1, 2)), np.zeros((3, 2)), 0.0)


def test_nearest_matches_brute_force_including_far_queries():
    rng = np.random.default_rng(2)
    p = rng.uniform(0, 100, (500, 2))
    q = np.concatenate([rng.uniform(0, 100, (200, 2)), rng.uniform(500, 900, (20, 2))])  # 20 far from all
    idx, dist = nearest(q, p, search_radius=5.0)
    dd = np.linalg.norm(q[:, None] - p[None], axis=-1)
    np.testing.assert_array_equal(idx, dd.argmin(1))
    np.testing.assert_allclose(dist, dd.min(1))
    idx2, dist2 = nearest(q, p, search_radius=5.0, exact=False)
    assert (idx2[200:] == -1).all() and np.isinf(dist2[200:]).all()
    with pytest.raises(ValueError, match="empty"):
        nearest(q, np.zeros((0, 2)))


def test_nearest_breaks_ties_towards_the_lower_index():
    # duplicated points (and equidistant ones) must resolve like argmin: the lowest index wins
    p = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [1.0, 0.0], [5.0, 5.0], [5.0, 5.0]])
    q = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0], [3.0, 3.0]])
    idx, dist = nearest(q, p, search_radius=2.0)
    dd = np.linalg.norm(q[:, None] - p[None], axis=-1)
    np.testing.assert_array_equal(idx, dd.argmin(1))
    np.testing.assert_array_equal(idx, [0, 0, 4, 4])
    np.testing.assert_allclose(dist, dd.min(1))
