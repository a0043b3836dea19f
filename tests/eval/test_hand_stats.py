"""Hand statistics (eval/hand_stats.py) on hands whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.skeleton import TEMPLATE, hand_rot_joints
from handprior_runtime.data import anatomy as ha
from handprior_runtime.eval.hand_stats import HELD_STD_DEG, hand_statistics, pooled, stats_table

ix = TEMPLATE.index


def _hanging(T: int) -> Motion:
    """Arms down at the sides, still: every frame is a relaxed one."""
    m = Motion.rest(TEMPLATE, T)
    for side, sign in (("left", -1.0), ("right", 1.0)):
        m.rotations[:, ix(f"{side}_shoulder")] = rot.axis_angle_to_matrix(np.array([0.0, 0.0, sign * np.radians(80.0)]))
    return m


def _set_curl(m: Motion, side: str, curl: np.ndarray) -> None:
    """Long fingers curled by ``curl`` (T,), thumb flat."""
    T = len(curl)
    c = np.zeros((T, 5))
    c[:, 1:] = curl[:, None]
    R = ha.finger_local_rotations(side, c, np.zeros((T, 5)), np.zeros(T))
    m.rotations[:, TEMPLATE.indices(hand_rot_joints(side)[1:])] = R


def test_flat_hands_bend_nothing_and_hold_still():
    s = hand_statistics(_hanging(40))
    for h in s["hands"]:
        assert h["held"] and h["joint_angle_deg"] == pytest.approx(0.0, abs=1e-6)
        assert h["flexion_std_deg"]["fingers"] == pytest.approx(0.0, abs=1e-6)
        assert h["relaxed_fraction"] == 1.0


def test_a_known_curl_reads_back_as_its_flexion():
    T = 60
    m = _hanging(T)
    curl = 0.3 + 0.2 * np.sin(np.linspace(0, 4 * np.pi, T))
    _set_curl(m, "left", curl)
    left, right = hand_statistics(m)["hands"]
    assert not left["held"] and right["held"]
    expected = ha.finger_angles(np.stack([np.zeros(T)] + [curl] * 4, -1), np.zeros((T, 5)), np.zeros(T))[..., 0]
    assert left["flexion_deg"]["mcp"] == pytest.approx(expected[:, [3, 6, 9, 12]].mean(), abs=1e-6)
    assert left["flexion_deg"]["pip"] == pytest.approx(expected[:, [4, 7, 10, 13]].mean(), abs=1e-6)
    assert left["flexion_std_deg"]["fingers"] == pytest.approx(expected[:, 3:].std(axis=0).mean(), abs=1e-6)
    assert left["flexion_std_deg"]["thumb"] == pytest.approx(0.0, abs=1e-6)
    assert left["flexion_speed_deg_s"]["fingers"] > 10.0
    assert left["total_flexion_std_deg"] > HELD_STD_DEG


def test_pooled_leaves_held_hands_out_and_counts_them():
    T = 60
    m = _hanging(T)
    _set_curl(m, "left", 0.3 + 0.2 * np.sin(np.linspace(0, 4 * np.pi, T)))
    _set_curl(m, "right", np.full(T, 0.9))  # a grip held the whole clip
    one = hand_statistics(m)
    p = pooled([one, one])
    assert (p["clips"], p["hands"], p["held"], p["frames"]) == (2, 4, 2, 2 * T)
    assert p["joint_angle_deg"] == pytest.approx(one["hands"][0]["joint_angle_deg"])  # the grip did not count
    table = stats_table([("a", p), ("b", p)])
    assert "2 clips, 4 s, 2 moving hands, 2 held still left out" in table
    assert table.count("\n") == 2 + 17 - 1  # header, rule, one row per statistic


def test_rejects_clips_off_the_template():
    from handprior_runtime.core.skeleton import Skeleton

    sk = Skeleton(("root",), (-1,), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="retarget it first"):
        hand_statistics(Motion(sk, np.broadcast_to(np.eye(3), (3, 1, 3, 3)).copy(), np.zeros((3, 1, 3)), 30.0))


def test_fingers_that_close_as_the_elbow_bends_read_as_coupled_to_it():
    T = 90
    m = _hanging(T)
    bend = 40.0 + 30.0 * np.sin(np.linspace(0, 4 * np.pi, T))  # degrees
    m.rotations[:, ix("left_elbow")] = rot.axis_angle_to_matrix(np.stack([np.zeros(T), -np.radians(bend), np.zeros(T)], -1))
    m.rotations[:, ix("right_elbow")] = rot.axis_angle_to_matrix(np.stack([np.zeros(T), np.radians(bend), np.zeros(T)], -1))
    _set_curl(m, "left", 0.2 + 0.005 * bend)  # closes as the elbow bends
    _set_curl(m, "right", 0.8 - 0.005 * bend)  # opens as it bends
    left, right = hand_statistics(m)["hands"]
    total = np.degrees(np.linalg.norm(rot.matrix_to_axis_angle(
        m.rotations[:, TEMPLATE.indices(hand_rot_joints("left")[1:])]), axis=-1)).sum(axis=1)
    assert left["elbow_coupling"] > 0.99 and right["elbow_coupling"] < -0.99
    assert left["elbow_gain"] == pytest.approx(np.polyfit(bend, total, 1)[0], rel=1e-3)
    assert left["elbow_gain"] > 0 > right["elbow_gain"]


def test_the_synthetic_column_takes_the_builds_fist_curl(real_bvh, capsys):
    """`--fist-curl` as in `handprior data build`: an angry bow's clenched
    hands bend less at 0.78 than at the joints' limits; a curl off the range
    is one line."""
    from handprior_runtime.eval.hand_stats import main, synthetic_stats

    angry = real_bvh.with_name("dataset-1_bow_angry_001.bvh")
    tight, captured_like = (pooled(synthetic_stats([angry], fist_curl=c))["joint_angle_deg"] for c in (1.0, 0.78))
    assert captured_like < tight
    assert main(["--captured", str(angry), "--fist-curl", "0.78"]) == 2  # a body rig has no captured fingers
    assert main(["--captured", str(angry), "--synthetic", str(angry.parent), "--fist-curl", "0.2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "the rig has no finger joints" in err[0]
    assert err[1:] == ["hand_stats: error: fist curl must be in (0.3, 1], got 0.2"]
