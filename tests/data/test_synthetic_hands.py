"""The procedural (SYNTHETIC) hand generator: limits, determinism, multimodality,
smoothness, body-driven gestures and dynamics, segment bookkeeping."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from handprior_runtime.data import anatomy as ha
from handprior_runtime.core import rotations as rot
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.skeleton import FINGER_JOINTS, HAND_JOINTS, TEMPLATE, hand_rot_joints
from handprior_runtime.data.synthetic_hands import GESTURES, HandSegment, detect_gestures, synthesize_hands

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "bandai-namco"
WAVE_CLIP = SHARED / "dataset-2" / "data" / "dataset-2_wave-right-hand_normal_001.bvh"
RUN_CLIP = SHARED / "dataset-2" / "data" / "dataset-2_run_normal_001.bvh"

SIDES = ("left", "right")
HAND_IDX = {s: TEMPLATE.indices(hand_rot_joints(s)) for s in SIDES}
FINGER_IDX = TEMPLATE.indices(FINGER_JOINTS)
UPPER_BODY_IDX = TEMPLATE.indices(["spine1", "spine2", "spine3", "neck", "left_collar", "right_collar",
                                   "left_shoulder", "right_shoulder", "left_elbow", "right_elbow"])
ix = TEMPLATE.index


# --- bodies --------------------------------------------------------------------


def _load_real(path: Path) -> Motion:
    if not path.is_file():
        pytest.skip(f"shared data not found: {path}")
    try:
        from handprior_runtime.core.retarget import load_motion
    except ImportError:  # the retargeter is not there yet
        pytest.skip("handprior_runtime.core.retarget.load_motion is not available")
    res = load_motion(path)
    motion = res[0] if isinstance(res, tuple) else res
    rots = motion.rotations.copy()
    rots[:, TEMPLATE.indices(HAND_JOINTS)] = np.eye(3)  # the contract: hand joints identity
    return Motion(motion.skeleton, rots, motion.positions.copy(), motion.fps)


@pytest.fixture(scope="module")
def wave_clip() -> Motion:
    return _load_real(WAVE_CLIP)


@pytest.fixture(scope="module")
def run_clip() -> Motion:
    return _load_real(RUN_CLIP)


def _rz(deg):
    return rot.euler_to_matrix(np.radians(np.stack([np.zeros_like(deg), np.zeros_like(deg), deg], -1)), "XYZ")


def _ry(deg):
    return rot.euler_to_matrix(np.radians(np.stack([np.zeros_like(deg), deg, np.zeros_like(deg)], -1)), "XYZ")


def _rx(deg):
    return rot.euler_to_matrix(np.radians(np.stack([deg, np.zeros_like(deg), np.zeros_like(deg)], -1)), "XYZ")


def _standing(T: int, fps: float = 30.0) -> Motion:
    """Arms hanging at the sides, elbows slightly bent, standing still."""
    m = Motion.rest(TEMPLATE, T, fps)
    m.rotations[:, ix("left_shoulder")] = _rz(np.array(-75.0))
    m.rotations[:, ix("right_shoulder")] = _rz(np.array(75.0))
    m.rotations[:, ix("left_elbow")] = _ry(np.array(-20.0))
    m.rotations[:, ix("right_elbow")] = _ry(np.array(20.0))
    return m


def _smooth_random_body(T: int, seed: int = 0, fps: float = 30.0) -> Motion:
    """Smooth random body rotations (no data needed), hands identity."""
    rng = np.random.default_rng(seed)
    m = _standing(T, fps)
    t = np.arange(T)[:, None] / fps
    for j in range(22):
        if TEMPLATE.names[j].endswith("_wrist"):
            continue
        f = rng.uniform(0.2, 1.5, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        aa = 0.35 * np.sin(2 * np.pi * f * t + ph)
        m.rotations[:, j] = m.rotations[:, j] @ rot.axis_angle_to_matrix(aa)
    m.positions[:, 0] = [0.0, 95.0, 0.0] + np.stack([10 * np.sin(t[:, 0]), 2 * np.cos(3 * t[:, 0]), 20 * t[:, 0]], -1)
    return m


def _waving_right(T: int = 150) -> Motion:
    m = _standing(T)
    t = np.arange(T) / 30.0
    m.rotations[:, ix("right_shoulder")] = np.eye(3)  # upper arm out to the side
    m.rotations[:, ix("right_elbow")] = _rz(-90.0 + 30.0 * np.sin(2 * np.pi * 2.0 * t))  # forearm up, wagging
    return m


def _running(T: int = 150) -> Motion:
    """Anti-phase arm swing, elbows bent, steady forward travel (no bounce)."""
    m = _standing(T)
    t = np.arange(T) / 30.0
    phi = 40.0 * np.sin(2 * np.pi * 1.4 * t)
    m.rotations[:, ix("left_shoulder")] = _rx(phi) @ _rz(np.array(-75.0))
    m.rotations[:, ix("right_shoulder")] = _rx(-phi) @ _rz(np.array(75.0))
    m.rotations[:, ix("left_elbow")] = _ry(np.array(-80.0))
    m.rotations[:, ix("right_elbow")] = _ry(np.array(80.0))
    m.positions[:, 0, 2] = 350.0 * t
    return m


def _bowing(T: int = 150) -> Motion:
    m = _standing(T)
    bend = 50.0 * np.clip(np.sin(np.pi * np.arange(T) / (T - 1)) * 1.6, 0.0, 1.0)
    m.rotations[:, ix("spine1")] = _rx(bend)
    return m


def _raising_left(T: int = 120) -> Motion:
    m = _standing(T)
    up = np.clip((np.arange(T) - 20) / 15.0, 0.0, 1.0)
    m.rotations[:, ix("left_shoulder")] = _rz(-75.0 + 160.0 * (up * up * (3 - 2 * up)))
    return m


def _punching_right(T: int = 120) -> Motion:
    m = _standing(T)
    t = np.arange(T)
    ext = np.clip((t - 50) / 4.0, 0.0, 1.0) * np.clip((75 - t) / 10.0, 0.0, 1.0)  # fast out, slower back
    # from a guard (upper arm forward-down, forearm up, fist at shoulder height) to a straight arm
    m.rotations[:, ix("right_shoulder")] = _rx(50.0 * (1.0 - ext)) @ _ry(np.array(90.0))
    m.rotations[:, ix("right_elbow")] = _rz(-110.0 * (1.0 - ext))
    return m


# --- metrics -----------------------------------------------------------------


def _hands(m: Motion, side: str) -> np.ndarray:
    return m.rotations[:, HAND_IDX[side]]


def _angles(m: Motion, side: str) -> np.ndarray:
    return ha.hand_angles(side, _hands(m, side))


def _jerk(R: np.ndarray, fps: float) -> float:
    d = np.diff(rot.matrix_to_r6d(R), n=3, axis=0) * fps**3
    return float(np.linalg.norm(d, axis=-1).mean())


def _geodesic_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    c = (np.einsum("...ij,...ij->...", A, B) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _check_coverage(segs: list[HandSegment], T: int) -> None:
    for side in SIDES:
        mine = sorted((s for s in segs if s.side in (side, "both")), key=lambda s: s.start)
        assert mine, side
        assert mine[0].start == 0 and mine[-1].end == T, side
        for a, b in zip(mine[:-1], mine[1:]):
            assert a.end == b.start, (side, a, b)
        for s in mine:
            assert 0 <= s.start < s.end <= T
            assert s.pose in ha.POSE_LIBRARY and s.gesture in GESTURES
            assert 0.0 <= s.tightness <= 1.0
            assert isinstance(s.caption, str) and "hand" in s.caption


# --- tests -------------------------------------------------------------------


def test_real_clip_within_limits_body_untouched_and_covered(wave_clip):
    before = wave_clip.rotations.copy()
    out, segs = synthesize_hands(wave_clip, content="wave-right-hand", style="normal", seed=0)
    np.testing.assert_array_equal(wave_clip.rotations, before)  # input not modified
    assert out.rotations.shape == wave_clip.rotations.shape and out.fps == wave_clip.fps
    body = list(range(22))  # the captured wrists included: only fingers are generated
    np.testing.assert_array_equal(out.rotations[:, body], wave_clip.rotations[:, body])
    np.testing.assert_array_equal(out.positions, wave_clip.positions)
    for side in SIDES:
        assert ha.within_limits(side, _hands(out, side), 1e-6).all()
        assert np.isfinite(_hands(out, side)).all()
        assert _geodesic_deg(_hands(out, side), np.eye(3)).mean() > 3.0  # hands were actually set
    _check_coverage(segs, wave_clip.num_frames)


def test_deterministic_per_seed(wave_clip):
    a, sa = synthesize_hands(wave_clip, content="wave-right-hand", seed=7)
    b, sb = synthesize_hands(wave_clip, content="wave-right-hand", seed=7)
    np.testing.assert_array_equal(a.rotations, b.rotations)
    assert sa == sb


def test_different_seeds_give_different_plausible_hands(wave_clip):
    outs = [synthesize_hands(wave_clip, content="wave-right-hand", seed=s) for s in range(6)]
    diffs = [_geodesic_deg(outs[0][0].rotations[:, FINGER_IDX], o.rotations[:, FINGER_IDX]).mean() for o, _ in outs[1:]]
    assert min(diffs) > 1.0 and np.mean(diffs) > 3.0, diffs
    # several behaviours: more than one wave pose and shifted boundaries across seeds
    wave_poses = {s.pose for _, segs in outs for s in segs if s.gesture == "wave"}
    assert len(wave_poses) >= 2, wave_poses
    starts = {tuple(s.start for s in segs if s.side in ("right", "both")) for _, segs in outs}
    assert len(starts) >= 3
    # the per-frame spread over seeds is large: the mean hand is not any of the samples
    mcp = np.stack([_angles(o, "right")[:, [4, 7, 10, 13], 0] for o, _ in outs])
    assert mcp.std(axis=0).mean() > 4.0


def test_jerk_comparable_to_the_body(wave_clip, run_clip):
    for clip, content in ((wave_clip, "wave-right-hand"), (run_clip, "run")):
        out, _ = synthesize_hands(clip, content=content, seed=1)
        body = _jerk(clip.rotations[:, UPPER_BODY_IDX], clip.fps)
        fingers = _jerk(out.rotations[:, FINGER_IDX], clip.fps)
        wrists = _jerk(out.rotations[:, TEMPLATE.indices(["left_wrist", "right_wrist"])], clip.fps)
        assert np.isfinite(fingers) and np.isfinite(wrists)
        assert fingers <= 3.0 * body, (content, fingers, body)
        assert wrists <= 3.0 * body, (content, wrists, body)
    # no frame-to-frame jumps anywhere (30 FPS): under 15 degrees per frame
    for side in SIDES:
        R = _hands(out, side)
        assert _geodesic_deg(R[1:], R[:-1]).max() < 15.0


def test_wave_clip_gives_a_right_wave_segment(wave_clip):
    for seed in range(3):
        _, segs = synthesize_hands(wave_clip, content="wave-right-hand", style="normal", seed=seed)
        right = [s for s in segs if s.side in ("right", "both") and s.gesture == "wave"]
        assert right, segs
        assert sum(s.end - s.start for s in right) > 0.5 * wave_clip.num_frames
        assert not [s for s in segs if s.side == "left" and s.gesture == "wave"]  # one-handed: asymmetric
        assert all(s.pose in ("splayed", "open", "flat", "relaxed") for s in right)
    # the body alone says so (no labels, as for an in-the-wild clip)
    runs = detect_gestures(wave_clip)
    assert sum(e - s for s, e, g in runs["right"] if g == "wave") > 0.5 * wave_clip.num_frames


def test_run_clip_loose_hands_both_sides(run_clip):
    out, segs = synthesize_hands(run_clip, content="run", seed=0)
    _check_coverage(segs, run_clip.num_frames)
    assert {s.gesture for s in segs} == {"run"}
    for side in SIDES:
        curl = _angles(out, side)[:, [4, 7, 10, 13], 0].mean()
        assert curl > 35.0, (side, curl)  # curled (loose fist or tighter)


def test_gestures_detected_from_the_body_without_labels():
    cases = {
        "wave": (_waving_right(), "right"),
        "run": (_running(), "left"),
        "bow": (_bowing(), "left"),
        "raise": (_raising_left(), "left"),
        "punch": (_punching_right(), "right"),
    }
    for gesture, (body, side) in cases.items():
        runs = detect_gestures(body)
        assert any(g == gesture for _, _, g in runs[side]), (gesture, runs)
        _, segs = synthesize_hands(body, seed=3)
        assert any(s.gesture == gesture and s.side in (side, "both") for s in segs), (gesture, segs)
    # running in place: no travel, both arms pumping
    in_place = _running()
    in_place.positions[:, 0] = in_place.positions[0, 0]
    runs = detect_gestures(in_place)
    assert all(g == "run" for side in SIDES for _, _, g in runs[side]), runs
    # a standing body gets no gesture even when the label asks for one
    _, segs = synthesize_hands(_standing(120), content="wave-right-hand", seed=0)
    assert {s.gesture for s in segs} <= {"idle"}


def test_punch_makes_a_tight_fist():
    out, segs = synthesize_hands(_punching_right(), content="punch", seed=2)
    punch = [s for s in segs if s.gesture == "punch" and s.side in ("right", "both")]
    assert punch and all(s.pose in ("fist", "loose_fist") for s in punch)
    assert max(s.tightness for s in punch) > 0.55


def test_fist_curl_holds_a_fist_where_captured_ones_are():
    """Curl 1 is the joints' anatomical limit (MCP 88, PIP 105 degrees), where the
    default generator's fists go; the captured closed hands of
    ../shared/data/real-fingers bend the long fingers' MCP 58-74 and PIP 78-84
    (anatomy.CAPTURED_FIST_CURL). With that ceiling a held fist is that tight,
    and still a fist; the same body and seed plan the same segments."""
    body = _punching_right()
    limit, segs = synthesize_hands(body, content="punch", seed=2)
    captured, segs_c = synthesize_hands(body, content="punch", seed=2, fist_curl=ha.CAPTURED_FIST_CURL)
    assert [(s.start, s.end, s.pose) for s in segs] == [(s.start, s.end, s.pose) for s in segs_c]
    fists = [s for s in segs_c if s.pose == "fist" and s.side in ("right", "both")]
    assert fists
    for m, (mcp_lo, mcp_hi), (pip_lo, pip_hi) in ((captured, (60.0, 74.0), (75.0, 90.0)), (limit, (76.0, 89.0), (92.0, 106.0))):
        a = _angles(m, "right")
        for s in fists:
            mcp, pip = a[s.start : s.end, [4, 7, 10, 13], 0].mean(), a[s.start : s.end, [5, 8, 11, 14], 0].mean()
            assert mcp_lo < mcp < mcp_hi and pip_lo < pip < pip_hi, (s, mcp, pip)
    with pytest.raises(ValueError, match=r"fist curl must be in \(0.3, 1\]"):
        synthesize_hands(body, seed=2, fist_curl=0.1)


def test_fingers_respond_to_wrist_acceleration():
    """A quick forearm flick (impulse) on a still body: the fingers and the
    wrist lag behind the acceleration, then settle."""
    T = 110
    base = _standing(T)
    flick = _standing(T)
    t = np.arange(T)
    theta = 40.0 * np.exp(-(((t - 50) / 4.0) ** 2))  # about the forearm's Z (toward the back of the hand)
    flick.rotations[:, ix("left_elbow")] = flick.rotations[:, ix("left_elbow")] @ _rz(theta)
    a0, s0 = synthesize_hands(base, seed=5, wrists="synthetic")
    a1, s1 = synthesize_hands(flick, seed=5, wrists="synthetic")
    assert [(s.start, s.end, s.pose) for s in s0] == [(s.start, s.end, s.pose) for s in s1]
    d = _angles(a1, "left") - _angles(a0, "left")
    alpha = np.gradient(np.gradient(np.radians(theta))) * 30.0**2
    mcp = d[:, [4, 7, 10, 13], 0].mean(axis=1)
    wrist = d[:, 0, 0]

    def best_corr(x):
        return max(np.corrcoef(alpha[: T - lag], x[lag:])[0, 1] for lag in range(0, 8))

    assert np.abs(mcp).max() > 1.0 and np.abs(wrist).max() > 2.0
    assert best_corr(mcp) > 0.6  # positive: fingers flex when the hand accelerates dorsally
    assert best_corr(wrist) > 0.6  # the wrist trails the forearm
    # settle: a second after the flick the response has died out
    assert np.abs(mcp[95:]).max() < 0.05 * np.abs(mcp).max()
    # the other hand did not move
    np.testing.assert_allclose(_angles(a1, "right"), _angles(a0, "right"), atol=1e-6)


def test_run_swing_lag_is_anti_phase():
    out, segs = synthesize_hands(_running(), seed=4)
    assert {s.gesture for s in segs} == {"run"}
    lag = {}
    for side in SIDES:
        a = _angles(out, side)
        x = a[:, 0, 0] + a[:, [4, 7, 10, 13], 0].mean(axis=1)  # wrist + finger flexion
        lag[side] = x[30:] - x[30:].mean()
    assert np.corrcoef(lag["left"], lag["right"])[0, 1] < -0.5


def test_two_handed_actions_share_segments():
    both = 0
    for seed in range(4):
        _, segs = synthesize_hands(_bowing(), content="bow", seed=seed)
        both += sum(1 for s in segs if s.side == "both" and s.gesture == "bow")
    assert both >= 2


def test_captions_name_the_side_and_the_hand_state(wave_clip):
    _, segs = synthesize_hands(wave_clip, content="wave-right-hand", seed=0)
    for s in segs:
        assert ("both hands" if s.side == "both" else f"{s.side} hand") in s.caption
    wave = next(s for s in segs if s.gesture == "wave")
    assert wave.caption.startswith("waves the right hand with")


def test_style_changes_tension():
    body = _smooth_random_body(120, seed=1)
    tight = {st: np.mean([s.tightness for seed in range(10)
                          for s in synthesize_hands(body, style=st, seed=seed)[1]]) for st in ("angry", "tired")}
    assert tight["angry"] > tight["tired"]


@pytest.mark.parametrize("T,fps", [(1, 30.0), (2, 30.0), (5, 30.0), (40, 60.0), (200, 24.0)])
def test_any_length_and_fps(T, fps):
    body = _smooth_random_body(T, seed=T, fps=fps)
    out, segs = synthesize_hands(body, content="dataset-1_dance-short", style="happy", seed=1)
    for side in SIDES:
        assert ha.within_limits(side, _hands(out, side), 1e-6).all()
    _check_coverage(segs, T)


def test_rejects_non_template_motion():
    from handprior_runtime.core.skeleton import Skeleton

    sk = Skeleton(("root",), (-1,), np.zeros((1, 3)))
    with pytest.raises(ValueError):
        synthesize_hands(Motion(sk, np.broadcast_to(np.eye(3), (3, 1, 3, 3)).copy(), np.zeros((3, 1, 3)), 30.0))


def test_fast_enough_for_long_clips():
    body = _smooth_random_body(300, seed=2)
    reps = 30
    long = Motion(TEMPLATE, np.concatenate([body.rotations] * reps), np.concatenate([body.positions] * reps), 30.0)
    assert long.num_frames == 9000
    synthesize_hands(body, seed=0)  # warm-up
    t0 = time.perf_counter()
    out, segs = synthesize_hands(long, content="walk", style="normal", seed=0)
    assert time.perf_counter() - t0 < 2.0
    _check_coverage(segs, 9000)
