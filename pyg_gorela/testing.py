r"""Testing tools for viewpoint invariance, usable on any forecaster.

Modelled on ``e3nn.util.test.assert_equivariant``: transform the input, run
the model, map the output back, and report the largest difference.
"""
import copy
import math
from typing import Callable, Iterable, Optional, Sequence, Tuple

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from pyg_gorela.geometry import rotate_vectors, wrap_angle
from pyg_gorela.models.forecast import Forecast

# Attributes of the scene schema that are positions or poses in the scene
# frame (everything else is viewpoint invariant by construction).
POSE_KEYS = (("lane", "pose"), ("agent", "pose"), ("agent", "history_pose"))
POINT_KEYS = (("agent", "y"), )


def transform_scene(data: HeteroData, angle: float,
                    translation: Sequence[float] = (0.0, 0.0)) -> HeteroData:
    r"""The scene seen after the rigid motion
    :math:`p \mapsto R(\theta) p + t` of the map (city) frame.

    Scene-frame coordinates are re-centred on the moved origin, so they only
    rotate: every pose and point of the schema is rotated about the scene
    origin, yaws shift by :math:`\theta`, and ``data.origin`` (float64)
    becomes :math:`R(\theta)\,o + t`. Works on single scenes and batches.
    """
    out = copy.copy(data)
    for node_type, key in POSE_KEYS + POINT_KEYS:
        store = data[node_type]
        if key not in store:
            continue
        value = store[key]
        theta = torch.tensor(angle, dtype=value.dtype, device=value.device)
        moved = rotate_vectors(value[..., :2], theta)
        if (node_type, key) in POSE_KEYS:
            yaw = wrap_angle(value[..., 2:] + theta)
            moved = torch.cat([moved, yaw], dim=-1)
        if key == "history_pose" and "history_observed" in store:
            # Unobserved steps carry zeros, which stay zeros.
            moved = moved * store.history_observed.unsqueeze(-1)
        out[node_type][key] = moved
    if "origin" in data:
        origin = data.origin.to(torch.float64)
        theta = torch.tensor(angle, dtype=torch.float64)
        out.origin = rotate_vectors(origin, theta) + torch.as_tensor(
            translation, dtype=torch.float64)
    return out


def _city_trajectories(forecast: Forecast, data: HeteroData) -> Tensor:
    if "origin" in data:
        return forecast.to_city(data.origin.to(torch.float64))
    return forecast.trajectories.to(torch.float64)


def se2_invariance_error(
    model: Callable[[HeteroData], Forecast],
    data: HeteroData,
    transforms: Optional[Iterable[Tuple[float, Sequence[float]]]] = None,
    seed: int = 0,
) -> float:
    r"""Largest distance in metres between a model's city-frame trajectories
    on ``data`` and on transformed copies of it, mapped back (and the largest
    absolute difference of the mode probabilities, whichever is larger).

    Args:
        model (callable): Maps a scene (batch) to a
            :class:`~pyg_gorela.models.Forecast`; e.g. a
            :class:`~pyg_gorela.models.GoRela` in ``eval()`` mode.
        data (HeteroData): A scene or a batch in the library's schema.
        transforms (iterable, optional): ``(angle, (tx, ty))`` pairs; by
            default three random rotations with translations up to 10 km.
        seed (int, optional): Seed of the default transforms.
    """
    if transforms is None:
        gen = torch.Generator().manual_seed(seed)
        transforms = []
        for scale in (0.0, 100.0, 10_000.0):
            angle = float(torch.rand(1, generator=gen)) * 2 * math.pi
            t = (torch.rand(2, generator=gen, dtype=torch.float64) - 0.5) * 2
            transforms.append((angle, (t * scale).tolist()))
    with torch.no_grad():
        reference = model(data)
        ref_city = _city_trajectories(reference, data)
        worst = 0.0
        for angle, translation in transforms:
            moved = transform_scene(data, angle, translation)
            forecast = model(moved)
            city = _city_trajectories(forecast, moved)
            back = rotate_vectors(
                city - torch.as_tensor(translation, dtype=torch.float64),
                torch.tensor(-angle, dtype=torch.float64))
            worst = max(worst, float((back - ref_city).norm(dim=-1).max()),
                        float((forecast.probabilities -
                               reference.probabilities).abs().max()))
    return worst


def assert_se2_invariant(model: Callable[[HeteroData], Forecast],
                         data: HeteroData, atol: float = 1e-3,
                         **kwargs) -> float:
    r"""Asserts :func:`se2_invariance_error` ``<= atol`` (metres); returns
    the error. Raises :class:`AssertionError` naming the error otherwise."""
    error = se2_invariance_error(model, data, **kwargs)
    if not error <= atol:
        raise AssertionError(
            f"model is not SE(2) invariant: its forecasts moved by "
            f"{error:.3g} m (or probability) under rotation + translation, "
            f"more than atol={atol:g}")
    return error
