"""How hands move: statistics to compare captured, synthetic and generated hands.

All on the template (:mod:`handprior_runtime.core.skeleton`), 30 FPS, from a
clip's local finger rotations decomposed into anatomical angles
(:func:`handprior_runtime.data.anatomy.hand_angles`; flexion positive toward
the palm) and its body's wrist speed. Per clip and hand, then averaged:

- ``joint_angle_deg``: mean angle of a finger joint from the flat hand (the
  template rest), over the 15 joints and all frames: how bent a hand is.
- ``flexion_deg``: mean flexion per joint kind (``mcp``, ``pip``, ``dip`` of
  the four fingers; ``cmc``, ``thumb_mcp``, ``ip`` of the thumb), over the
  relaxed frames: the arm hanging at the side (wrist at most ``HANG_CM`` above
  its hip joint) and the wrist slower than ``RELAXED_CM_S``; all frames where
  a clip has none.
- ``flexion_std_deg``: how far each joint's flexion wanders over a clip (its
  standard deviation over time, mean over joints), fingers and thumb apart.
- ``flexion_speed_deg_s``: mean absolute flexion velocity per joint, fingers
  and thumb apart: how busy the fingers are.
- ``arm_coupling``: correlation over time between the hand's total finger
  flexion speed and its wrist's speed (smoothed over ``COUPLING_SMOOTH_S``),
  and ``arm_gain``: the fitted finger speed (deg/s per joint) per 100 cm/s of
  wrist speed: how finger motion follows the arm.
- ``elbow_coupling``: correlation over time between the hand's total finger
  flexion (the sum of its joint angles from rest) and its elbow's bend, and
  ``elbow_gain``: the fitted degrees of total flexion per degree of elbow.
  Captured hands close as the elbow bends (0.56-0.74 on the real-finger clips,
  3-6 deg per deg), far more than they follow the wrist's speed.
- ``total_flexion_std_deg``: the standard deviation over time of the sum of
  a hand's joint angles from rest (what `bvhcheck realfingers` correlates).

A hand whose total flexion varies by less than ``HELD_STD_DEG`` over the whole
clip is *held* (it grips something, or was never animated): it is counted,
but left out of the averages, which would otherwise take a grip for a rest.

:func:`hand_statistics` takes one clip (per hand); :func:`pooled` averages the
moving hands of many clips (weighted by frames); :func:`stats_table` writes
the markdown table of the evaluation report. ``python -m handprior_runtime.eval.hand_stats`` prints it
for captured, synthetic and (given completed clips) generated hands.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.skeleton import TEMPLATE, hand_rot_joints
from handprior_runtime.data import anatomy as ha

HELD_STD_DEG = 10.0  # total-flexion std under which a hand is held still (as bvhcheck treats it)
HANG_CM = 10.0
RELAXED_CM_S = 50.0  # wrist speed (relative to the pelvis) under which a hand counts as relaxed
COUPLING_SMOOTH_S = 0.25  # speeds are compared after a Gaussian of this width (s)
SIDES = ("left", "right")

# Row of each joint kind in the 15 finger joints (thumb1..3, index1..3, ..., pinky1..3).
KINDS: dict[str, list[int]] = {
    "cmc": [0], "thumb_mcp": [1], "ip": [2],
    "mcp": [3, 6, 9, 12], "pip": [4, 7, 10, 13], "dip": [5, 8, 11, 14],
}
THUMB, LONG = [0, 1, 2], list(range(3, 15))


def _finger_idx(side: str) -> list[int]:
    return TEMPLATE.indices(hand_rot_joints(side)[1:])


def elbow_bend_deg(pos: np.ndarray, side: str) -> np.ndarray:
    """(..., J, 3) template joint positions (the 22 body joints are enough) -> (...) the
    elbow's flexion: 0 with the arm straight."""
    sh, el, wr = (pos[..., TEMPLATE.index(f"{side}_{j}"), :] for j in ("shoulder", "elbow", "wrist"))
    upper, fore = el - sh, wr - el
    cos = (upper * fore).sum(-1) / np.maximum(np.linalg.norm(upper, axis=-1) * np.linalg.norm(fore, axis=-1), 1e-9)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def hand_statistics(motion: Motion) -> dict:
    """The module docstring's statistics of one template clip, per hand:
    ``{"frames": T, "hands": [{"side", "held", statistic: value, ...}, ...]}``."""
    if motion.skeleton.names != TEMPLATE.names:
        raise ValueError("hand_statistics expects a clip on skeleton.TEMPLATE; retarget it first")
    fps = float(motion.fps)
    _, pos = motion.fk()
    pelvis = pos[:, TEMPLATE.index("pelvis")]
    per_side = []
    for side in SIDES:
        R = motion.rotations[:, _finger_idx(side)]
        flex = ha.hand_angles(side, R)[..., 0]  # (T, 15) degrees
        angle = np.degrees(np.linalg.norm(rot.matrix_to_axis_angle(R), axis=-1))  # (T, 15)
        wrist = pos[:, TEMPLATE.index(f"{side}_wrist")] - pelvis
        hanging = pos[:, TEMPLATE.index(f"{side}_wrist"), 1] < pos[:, TEMPLATE.index(f"{side}_hip"), 1] + HANG_CM
        speed = np.linalg.norm(np.gradient(wrist, axis=0), axis=-1) * fps if len(wrist) > 1 else np.zeros(len(wrist))
        flex_speed = np.abs(np.gradient(flex, axis=0)) * fps if len(flex) > 1 else np.zeros_like(flex)
        relaxed = (speed < RELAXED_CM_S) & hanging
        pick = relaxed if relaxed.any() else np.ones_like(relaxed)
        sigma = COUPLING_SMOOTH_S * fps
        s_arm = gaussian_filter1d(speed, sigma) if len(speed) > 2 else speed
        s_fing = gaussian_filter1d(flex_speed.mean(axis=1), sigma) if len(speed) > 2 else flex_speed.mean(axis=1)
        coupling = float(np.corrcoef(s_arm, s_fing)[0, 1]) if s_arm.std() > 1e-6 and s_fing.std() > 1e-6 else 0.0
        gain = float(np.polyfit(s_arm / 100.0, s_fing, 1)[0]) if s_arm.std() > 1e-6 else 0.0
        total = angle.sum(axis=1)
        elbow = elbow_bend_deg(pos, side)
        e_coupling = float(np.corrcoef(elbow, total)[0, 1]) if elbow.std() > 1e-6 and total.std() > 1e-6 else 0.0
        e_gain = float(np.polyfit(elbow, total, 1)[0]) if elbow.std() > 1e-6 else 0.0
        per_side.append({
            "side": side,
            "held": bool(total.std() < HELD_STD_DEG),
            "joint_angle_deg": float(angle.mean()),
            "flexion_deg": {k: float(flex[pick][:, rows].mean()) for k, rows in KINDS.items()},
            "flexion_std_deg": {"fingers": float(flex[:, LONG].std(axis=0).mean()), "thumb": float(flex[:, THUMB].std(axis=0).mean())},
            "flexion_speed_deg_s": {"fingers": float(flex_speed[:, LONG].mean()), "thumb": float(flex_speed[:, THUMB].mean())},
            "arm_coupling": coupling,
            "arm_gain": gain,
            "elbow_coupling": e_coupling,
            "elbow_gain": e_gain,
            "total_flexion_std_deg": float(total.std()),
            "relaxed_fraction": float(relaxed.mean()),
        })
    return {"frames": motion.num_frames, "hands": per_side}


def _mean(items: list[dict], weights: list[float]) -> dict:
    w = np.asarray(weights, dtype=np.float64) / np.sum(weights)
    out: dict = {}
    for key, value in items[0].items():
        if isinstance(value, dict):
            out[key] = _mean([it[key] for it in items], list(w))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[key] = float(np.sum([wi * it[key] for wi, it in zip(w, items)]))
    return out


def pooled(stats: list[dict]) -> dict:
    """The moving hands of many clips averaged, each weighted by its clip's
    frames; ``clips``, ``frames``, ``hands`` and ``held`` count what went in."""
    if not stats:
        raise ValueError("no clips to pool")
    hands = [(h, s["frames"]) for s in stats for h in s["hands"]]
    moving = [(h, f) for h, f in hands if not h["held"]] or hands
    out = _mean([h for h, _ in moving], [f for _, f in moving])
    # The relaxed pose is an average over relaxed frames, wherever they fall.
    relaxed = [f * max(h["relaxed_fraction"], 1e-9) for h, f in moving]
    out["flexion_deg"] = _mean([h["flexion_deg"] for h, _ in moving], relaxed)
    out.update(clips=len(stats), frames=int(sum(s["frames"] for s in stats)), hands=len(hands),
               held=sum(1 for h, _ in hands if h["held"]))
    return out


_ROWS = [
    ("mean joint angle from flat (deg)", lambda s: s["joint_angle_deg"]),
    *[(f"relaxed {k.replace('_', ' ').upper() if len(k) <= 3 else k.replace('_', ' ')} flexion (deg)",
       (lambda k: lambda s: s["flexion_deg"][k])(k)) for k in ("mcp", "pip", "dip", "cmc", "thumb_mcp", "ip")],
    ("flexion std over time, fingers (deg)", lambda s: s["flexion_std_deg"]["fingers"]),
    ("flexion std over time, thumb (deg)", lambda s: s["flexion_std_deg"]["thumb"]),
    ("flexion speed, fingers (deg/s)", lambda s: s["flexion_speed_deg_s"]["fingers"]),
    ("flexion speed, thumb (deg/s)", lambda s: s["flexion_speed_deg_s"]["thumb"]),
    ("finger speed vs wrist speed, correlation", lambda s: s["arm_coupling"]),
    ("finger speed per 100 cm/s of wrist (deg/s)", lambda s: s["arm_gain"]),
    ("total flexion vs elbow bend, correlation", lambda s: s["elbow_coupling"]),
    ("total flexion per degree of elbow bend (deg/deg)", lambda s: s["elbow_gain"]),
    ("std over time of total flexion (deg)", lambda s: s["total_flexion_std_deg"]),
    ("relaxed frames (arm hanging at the side, wrist slow)", lambda s: s["relaxed_fraction"]),
]


def stats_table(columns: list[tuple[str, dict]]) -> str:
    """Markdown: one row per statistic, one column per source (:func:`pooled` stats)."""
    head = "| statistic | " + " | ".join(
        f"{name} ({s['clips']} clips, {s['frames'] / 30.0:.0f} s, {s['hands'] - s['held']} moving hands"
        + (f", {s['held']} held still left out)" if s["held"] else ")") for name, s in columns) + " |"
    lines = [head, "|---|" + "---:|" * len(columns)]
    for label, get in _ROWS:
        lines.append(f"| {label} | " + " | ".join(f"{get(s):.2f}" if abs(get(s)) < 10 else f"{get(s):.1f}" for _, s in columns) + " |")
    return "\n".join(lines)


# --- the three sources ----------------------------------------------------------------


def captured_stats(paths: list[Path], rig: str | None = None) -> list[dict]:
    """Statistics of clips whose rigs carry captured fingers (any rig)."""
    from handprior_runtime.core.retarget import load_motion

    out = []
    for p in paths:
        motion, rt, _ = load_motion(p, rig)
        if not rt.has_fingers:
            raise ValueError(f"{p}: the rig has no finger joints, so no captured hands to measure")
        out.append(hand_statistics(motion))
    return out


def synthetic_stats(paths: list[Path], seed: int = 0, fist_curl: float = ha.FIST_CURL) -> list[dict]:
    """Statistics of the synthetic generator's fingers on body clips (as the data build makes them)."""
    from handprior_runtime.core.retarget import load_motion
    from handprior_runtime.data.build import CAPTURED, SYNTHETIC, wrists_captured
    from handprior_runtime.data.labels import clip_labels
    from handprior_runtime.data.synthetic_hands import synthesize_hands

    out = []
    for i, p in enumerate(paths):
        motion, _, _ = load_motion(p)
        content, style = clip_labels(p)
        wrists = CAPTURED if wrists_captured(motion) else SYNTHETIC
        motion, _ = synthesize_hands(motion, content=content, style=style, seed=seed * 100003 + i, wrists=wrists,
                                      fist_curl=fist_curl)
        out.append(hand_statistics(motion))
    return out


def _bvh_files(d: str) -> list[Path]:
    p = Path(d)
    files = sorted(p.glob("*.bvh")) if p.is_dir() else [p]
    if not files:
        raise ValueError(f"{d}: no .bvh files")
    return files


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m handprior_runtime.eval.hand_stats", description=__doc__.split("\n")[0])
    ap.add_argument("--captured", required=True, help="folder (or file) of BVH clips with captured fingers")
    ap.add_argument("--synthetic", help="folder of body-only BVH clips to put synthetic fingers on")
    ap.add_argument("--every", type=int, default=1, help="use every n-th synthetic clip")
    ap.add_argument("--fist-curl", type=float, default=ha.FIST_CURL,
                    help="the synthetic fingers' tightest curl, as `handprior data build --fist-curl`")
    ap.add_argument("--generated", help="folder of completed clips (handprior complete outputs)")
    args = ap.parse_args(argv)
    try:
        ha.check_fist_curl(args.fist_curl)  # before minutes of clips are read
        cols = [("captured", pooled(captured_stats(_bvh_files(args.captured))))]
        if args.synthetic:
            files = sorted(Path(args.synthetic).rglob("*.bvh"))[:: max(1, args.every)]
            cols.append(("synthetic", pooled(synthetic_stats(files, fist_curl=args.fist_curl))))
        if args.generated:
            cols.append(("generated", pooled(captured_stats(_bvh_files(args.generated)))))
    except (ValueError, OSError) as exc:
        print(f"hand_stats: error: {exc}", file=sys.stderr)
        return 2
    print(stats_table(cols))
    return 0


if __name__ == "__main__":
    sys.exit(main())
