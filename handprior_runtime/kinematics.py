"""Forward kinematics, and the motion container every stage passes around.

FK follows the column-vector convention of :mod:`handprior_runtime.rotations`:
``R_global[j] = R_global[p] @ R_local[j]`` and
``p_global[j] = p_global[p] + R_global[p] @ t_local[j]``, where ``t_local`` is the
joint's local translation (its offset, or its animated position channels). The
root's ``t_local`` is its world position.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from . import rotations as rot
from .skeleton import Skeleton


def forward_kinematics(parents, local_rot, local_pos):
    """Global orientations and positions from local ones.

    parents: sequence of J parent indices (-1 for a root), parents first.
    local_rot: (..., J, 3, 3); local_pos: (..., J, 3). numpy or torch (then
    differentiable). Returns ``(global_rot (..., J, 3, 3), global_pos (..., J, 3))``.
    """
    is_torch = isinstance(local_rot, torch.Tensor)
    g_rot: list = []
    g_pos: list = []
    for j, p in enumerate(parents):
        if p < 0:
            g_rot.append(local_rot[..., j, :, :])
            g_pos.append(local_pos[..., j, :])
        else:
            g_rot.append(g_rot[p] @ local_rot[..., j, :, :])
            g_pos.append(g_pos[p] + (g_rot[p] @ local_pos[..., j, :, None])[..., 0])
    if is_torch:
        return torch.stack(g_rot, dim=-3), torch.stack(g_pos, dim=-2)
    return np.stack(g_rot, axis=-3), np.stack(g_pos, axis=-2)


def global_to_local(parents, global_rot):
    """Inverse of the rotation part of FK: ``R_local[j] = R_global[p]^T R_global[j]``."""
    is_torch = isinstance(global_rot, torch.Tensor)
    out = []
    for j, p in enumerate(parents):
        g = global_rot[..., j, :, :]
        out.append(g if p < 0 else rot.transpose(global_rot[..., p, :, :]) @ g)
    return torch.stack(out, dim=-3) if is_torch else np.stack(out, axis=-3)


@dataclass
class Motion:
    """A clip on one skeleton.

    rotations: (T, J, 3, 3) local rotation matrices.
    positions: (T, J, 3) local translations; row 0 of a root is its world
        position. Joints without animated translation carry their offset.
    fps: frames per second.
    """

    skeleton: Skeleton
    rotations: np.ndarray
    positions: np.ndarray
    fps: float

    def __post_init__(self) -> None:
        T, J = self.rotations.shape[:2]
        if J != len(self.skeleton) or self.positions.shape != (T, J, 3):
            raise ValueError(
                f"motion arrays do not fit the skeleton: rotations {self.rotations.shape}, "
                f"positions {self.positions.shape}, {len(self.skeleton)} joints"
            )

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def root_translation(self) -> np.ndarray:
        return self.positions[:, 0]

    def fk(self) -> tuple[np.ndarray, np.ndarray]:
        """Global (T, J, 3, 3) orientations and (T, J, 3) positions."""
        return forward_kinematics(self.skeleton.parents, self.rotations, self.positions)

    def slice(self, start: int, stop: int) -> "Motion":
        return replace(self, rotations=self.rotations[start:stop], positions=self.positions[start:stop])

    @classmethod
    def rest(cls, skeleton: Skeleton, num_frames: int, fps: float = 30.0) -> "Motion":
        rots = rot.identity((num_frames, len(skeleton)))
        pos = np.broadcast_to(skeleton.offsets, (num_frames, len(skeleton), 3)).copy()
        return cls(skeleton, rots, pos, fps)
