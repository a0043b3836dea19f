"""Forward kinematics, and the motion container every stage passes around.

FK follows the column-vector convention of :mod:`handprior_runtime.core.rotations`:
``R_global[j] = R_global[p] @ R_local[j]`` and
``p_global[j] = p_global[p] + R_global[p] @ t_local[j]``, where ``t_local`` is the
joint's local translation (its offset, or its animated position channels). The
root's ``t_local`` is its world position.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.skeleton import Skeleton


def depth_levels(parents) -> list[tuple[np.ndarray, np.ndarray]]:
    """Joints grouped by depth, each level with its joints' parents: FK then
    takes one batched matmul per level instead of one per joint."""
    parents = tuple(int(p) for p in parents)
    if parents not in _LEVELS:
        depth = []
        for p in parents:
            depth.append(0 if p < 0 else depth[p] + 1)
        depth_arr = np.array(depth)
        _LEVELS[parents] = [
            (np.flatnonzero(depth_arr == d), np.array([parents[j] for j in np.flatnonzero(depth_arr == d)]))
            for d in range(1, int(depth_arr.max(initial=0)) + 1)
        ]
    return _LEVELS[parents]


_LEVELS: dict[tuple[int, ...], list[tuple[np.ndarray, np.ndarray]]] = {}


def forward_kinematics(parents, local_rot, local_pos):
    """Global orientations and positions from local ones.

    parents: sequence of J parent indices (-1 for a root), parents first.
    local_rot: (..., J, 3, 3); local_pos: (..., J, 3). numpy or torch (then
    differentiable). Returns ``(global_rot (..., J, 3, 3), global_pos (..., J, 3))``.
    """
    if isinstance(local_rot, torch.Tensor):
        # Out-of-place per level keeps autograd happy.
        g_rot, g_pos = local_rot.clone(), local_pos.clone()
        for joints, pars in depth_levels(parents):
            j = torch.as_tensor(joints, device=local_rot.device)
            pr = torch.as_tensor(pars, device=local_rot.device)
            pg = g_rot.index_select(-3, pr)
            new_rot = pg @ local_rot.index_select(-3, j)
            new_pos = g_pos.index_select(-2, pr) + (pg @ local_pos.index_select(-2, j)[..., None])[..., 0]
            g_rot = g_rot.index_copy(-3, j, new_rot)
            g_pos = g_pos.index_copy(-2, j, new_pos)
        return g_rot, g_pos
    g_rot, g_pos = np.array(local_rot, copy=True), np.array(local_pos, copy=True)
    for joints, pars in depth_levels(parents):
        pg = g_rot[..., pars, :, :]
        g_rot[..., joints, :, :] = pg @ local_rot[..., joints, :, :]
        g_pos[..., joints, :] = g_pos[..., pars, :] + (pg @ local_pos[..., joints, :, None])[..., 0]
    return g_rot, g_pos


def global_rotations(parents, local_rot: np.ndarray) -> np.ndarray:
    """The rotation half of :func:`forward_kinematics` (numpy): where positions are
    not needed, e.g. retargeting rotations, it costs half as much."""
    g_rot = np.array(local_rot, copy=True)
    for joints, pars in depth_levels(parents):
        g_rot[..., joints, :, :] = g_rot[..., pars, :, :] @ local_rot[..., joints, :, :]
    return g_rot


def joint_position(parents, global_rot: np.ndarray, local_pos: np.ndarray, j: int) -> np.ndarray:
    """(..., 3) world position of joint ``j`` alone, along its chain of ancestors
    (given the global rotations): the root of a retarget without the whole FK."""
    chain = [j]
    while parents[chain[-1]] >= 0:
        chain.append(int(parents[chain[-1]]))
    pos = np.array(local_pos[..., chain[-1], :], copy=True)
    for child, parent in zip(reversed(chain[:-1]), reversed(chain[1:])):
        pos += (global_rot[..., parent, :, :] @ local_pos[..., child, :, None])[..., 0]
    return pos


def global_to_local(parents, global_rot):
    """Inverse of the rotation part of FK: ``R_local[j] = R_global[p]^T R_global[j]``."""
    par = np.asarray(parents)
    child = np.flatnonzero(par >= 0)
    if isinstance(global_rot, torch.Tensor):
        c = torch.as_tensor(child, device=global_rot.device)
        pg = global_rot.index_select(-3, torch.as_tensor(par[child], device=global_rot.device))
        return global_rot.index_copy(-3, c, rot.transpose(pg) @ global_rot.index_select(-3, c))
    out = np.array(global_rot, copy=True)
    out[..., child, :, :] = rot.transpose(global_rot[..., par[child], :, :]) @ global_rot[..., child, :, :]
    return out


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

    def global_rotations(self) -> np.ndarray:
        """Global (T, J, 3, 3) orientations only (half the cost of :meth:`fk`)."""
        return global_rotations(self.skeleton.parents, self.rotations)

    def slice(self, start: int, stop: int) -> "Motion":
        return replace(self, rotations=self.rotations[start:stop], positions=self.positions[start:stop])

    @classmethod
    def rest(cls, skeleton: Skeleton, num_frames: int, fps: float = 30.0) -> "Motion":
        rots = rot.identity((num_frames, len(skeleton)))
        pos = np.broadcast_to(skeleton.offsets, (num_frames, len(skeleton), 3)).copy()
        return cls(skeleton, rots, pos, fps)
