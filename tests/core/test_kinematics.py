"""Forward kinematics against an independent computation on a real clip."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import read_bvh
from handprior_runtime.core.kinematics import Motion, forward_kinematics, global_to_local
from handprior_runtime.core.retarget import bvh_to_motion
from handprior_runtime.core.skeleton import TEMPLATE


def _independent_positions(data, frame: int) -> np.ndarray:
    """World positions by walking the hierarchy with scipy rotations and 4x4
    homogeneous transforms, straight from the BVH channel values."""
    out = np.zeros((len(data.joints), 3))
    mats = [None] * len(data.joints)
    col = 0
    for j, joint in enumerate(data.joints):
        vals = dict(zip(joint.channels, data.motion[frame, col : col + len(joint.channels)]))
        col += len(joint.channels)
        t = np.array([vals.get(a + "position", joint.offset[i]) for i, a in enumerate("XYZ")])
        order = "".join(c[0] for c in joint.channels if c.endswith("rotation"))
        angles = [vals[a + "rotation"] for a in order]
        local = np.eye(4)
        local[:3, :3] = Rotation.from_euler(order, angles, degrees=True).as_matrix() if order else np.eye(3)
        local[:3, 3] = t
        mats[j] = local if joint.parent < 0 else mats[joint.parent] @ local
        out[j] = mats[j][:3, 3]
    return out


def test_fk_matches_independent_positions_on_real_clip(real_bvh):
    data = read_bvh(real_bvh)
    motion = bvh_to_motion(data)
    _, pos = motion.fk()
    for frame in (0, 40, data.num_frames - 1):
        np.testing.assert_allclose(pos[frame], _independent_positions(data, frame), atol=1e-6)
    # A standing person: head well above the feet, in centimetres.
    head, toe = data.names.index("Head"), data.names.index("Toes_L")
    assert 120 < pos[0, head, 1] - pos[0, toe, 1] < 200


def test_torch_fk_matches_numpy_and_global_to_local_inverts():
    rng = np.random.default_rng(1)
    R = rot.axis_angle_to_matrix(rng.normal(scale=0.5, size=(3, len(TEMPLATE), 3)))
    P = np.broadcast_to(TEMPLATE.offsets, (3, len(TEMPLATE), 3)).copy()
    g, p = forward_kinematics(TEMPLATE.parents, R, P)
    gt, pt = forward_kinematics(TEMPLATE.parents, torch.tensor(R), torch.tensor(P))
    np.testing.assert_allclose(gt.numpy(), g, atol=1e-10)
    np.testing.assert_allclose(pt.numpy(), p, atol=1e-10)
    np.testing.assert_allclose(global_to_local(TEMPLATE.parents, g), R, atol=1e-10)


def test_rest_pose_is_a_t_pose():
    _, pos = Motion.rest(TEMPLATE, 1).fk()
    lw, rw = pos[0, TEMPLATE.index("left_wrist")], pos[0, TEMPLATE.index("right_wrist")]
    assert lw[0] > 50 and rw[0] < -50 and abs(lw[1] - rw[1]) < 1e-9  # arms out to the sides, level
    assert pos[0, TEMPLATE.index("head")][1] > pos[0, 0][1] + 50
