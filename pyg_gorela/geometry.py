"""SE(2) helpers shared by the layers, the builders and the model.

A pose is ``(x, y, yaw)`` with ``yaw`` in radians; pose tensors are ``[N, 3]``.
Everything here is a plain differentiable tensor function that works in any
floating dtype, so that the city-frame work can stay in ``float64`` until a
scene has been re-centred on a local origin.
"""

import math
from typing import Tuple

import torch
from torch import Tensor


def wrap_angle(angle: Tensor) -> Tensor:
    r"""Wraps angles (radians) into :math:`[-\pi, \pi)`."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def heading_vector(yaw: Tensor) -> Tensor:
    r"""Unit heading vectors :math:`[\cos \psi, \sin \psi]` of shape
    ``[..., 2]``."""
    return torch.stack([torch.cos(yaw), torch.sin(yaw)], dim=-1)


def rotation_matrix(yaw: Tensor) -> Tensor:
    r"""Rotation matrices ``[..., 2, 2]`` that rotate a vector by ``yaw``."""
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)


def to_local(points: Tensor, pose: Tensor) -> Tensor:
    r"""Expresses points ``[..., 2]`` in the frame of ``pose`` ``[..., 3]``
    (origin at the pose's centroid, x-axis along its heading)."""
    delta = points - pose[..., :2]
    cos, sin = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    return torch.stack([cos * delta[..., 0] + sin * delta[..., 1], -sin * delta[..., 0] + cos * delta[..., 1]], dim=-1)


def to_global(points: Tensor, pose: Tensor) -> Tensor:
    r"""Inverse of :func:`to_local`: maps points ``[..., 2]`` given in the
    frame of ``pose`` ``[..., 3]`` back to the frame the pose lives in."""
    cos, sin = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    x, y = points[..., 0], points[..., 1]
    return torch.stack([cos * x - sin * y + pose[..., 0], sin * x + cos * y + pose[..., 1]], dim=-1)


def rotate_vectors(vectors: Tensor, angle: Tensor) -> Tensor:
    r"""Rotates vectors ``[..., 2]`` by ``angle`` (broadcastable)."""
    cos, sin = torch.cos(angle), torch.sin(angle)
    x, y = vectors[..., 0], vectors[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)


def transform_poses(pose: Tensor, rotation: float | Tensor, translation: Tuple[float, float] | Tensor) -> Tensor:
    r"""Applies the rigid motion :math:`p \mapsto R(\theta) p + t` to poses
    ``[..., 3]``: centroids are rotated and translated, yaws are shifted by
    :math:`\theta` (and wrapped)."""
    rotation = torch.as_tensor(rotation, dtype=pose.dtype, device=pose.device)
    translation = torch.as_tensor(translation, dtype=pose.dtype, device=pose.device)
    xy = rotate_vectors(pose[..., :2], rotation) + translation
    yaw = wrap_angle(pose[..., 2] + rotation)
    return torch.cat([xy, yaw.unsqueeze(-1)], dim=-1)


def transform_points(points: Tensor, rotation: float | Tensor, translation: Tuple[float, float] | Tensor) -> Tensor:
    r"""Applies :math:`p \mapsto R(\theta) p + t` to points ``[..., 2]``."""
    rotation = torch.as_tensor(rotation, dtype=points.dtype, device=points.device)
    translation = torch.as_tensor(translation, dtype=points.dtype, device=points.device)
    return rotate_vectors(points, rotation) + translation
