"""In-the-wild inputs built from test clips the model never trained on: the clip
on another rig (Mixamo names, metres, Z up, A-pose, 24 FPS, no fingers) as a BVH
file through whole-clip completion, and the body cut to its upper half through
engine sessions; scored for root error, jerk, frozen hands, joint limits, NaN."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from handprior_runtime.core.bvh import format_bvh, parse_bvh
from handprior_runtime.core.constants import MODEL_FPS
from handprior_runtime.core.example_rigs import mixamo_rig
from handprior_runtime.core.features import apply_hands, body_features, hand_state
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.retarget import PRESETS, bvh_to_motion, build_retargeter, motion_to_bvh, resample, to_source, to_template
from handprior_runtime.core.skeleton import BODY_JOINTS, LOWER_BODY_JOINTS, TEMPLATE, hand_subtree
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.engine.session import RigSpec, build_rig
from handprior_runtime.eval import metrics as M
from handprior_runtime.eval.clips import EvalClip
from handprior_runtime.eval.generate import generate
from handprior_runtime.eval.report import fmt, write_json
from handprior_runtime.eval.scoring import world_hand_positions

FROZEN_VARIANCE_CM2 = 0.05  # hand motion variance below this (cm^2, forearm frame) counts as frozen hands
LIMITS_OK_FRACTION = 0.95  # share of hand rotations inside the anatomical limits that counts as respected


def to_mixamo_bvh(motion: Motion, fps: float = 24.0) -> str:
    """A template body clip as a Mixamo-rig BVH at ``fps`` (the in-the-wild input)."""
    rig = mixamo_rig(fingers=False, fps=fps)
    m = resample(motion, fps)
    rest = Motion.rest(bvh_to_motion(rig).skeleton, m.num_frames, fps)  # the rig's zero pose: its retargeter's too
    on_rig = to_source(m, rest, build_retargeter(rest, PRESETS["mixamo"]), BODY_JOINTS)
    return format_bvh(motion_to_bvh(on_rig, rig))


def upper_body_only(motion: Motion) -> Motion:
    """The clip with the legs held at their rest pose (identity local rotations)."""
    rots = motion.rotations.copy()
    rots[:, TEMPLATE.indices(LOWER_BODY_JOINTS)] = np.eye(3)
    return Motion(motion.skeleton, rots, motion.positions.copy(), motion.fps)


def _wild_checks(hands: np.ndarray, body: np.ndarray, gt_hands: np.ndarray, gt_body: np.ndarray,
                 reference: np.ndarray | None, world: np.ndarray) -> dict:
    finite = bool(np.isfinite(hands).all())
    T = min(len(hands), len(gt_hands))
    out = {"frames": int(len(hands)), "finite": finite}
    if not finite:
        return {**out, "ok": False}
    var = M.hand_motion_variance(hands, body)
    lim = M.within_limits_fraction(hands, body)
    out.update(
        root_err_deg=M.root_error(hands[:T], gt_hands[:T], body[:T], gt_body[:T]),
        jerk=M.jerk(world) if len(world) >= 4 else float("nan"),
        hand_motion_variance_cm2=var,
        gt_hand_motion_variance_cm2=M.hand_motion_variance(gt_hands, gt_body),
        within_limits=lim,
        frozen=bool(var < FROZEN_VARIANCE_CM2),
    )
    if reference is not None:
        Tr = min(T, len(reference))
        out["root_err_vs_clean_deg"] = M.root_error(hands[:Tr], reference[:Tr], body[:Tr], gt_body[:Tr])
    out["ok"] = bool(finite and not out["frozen"] and lim >= LIMITS_OK_FRACTION)
    return out


def run_wild(engine, clips: list[EvalClip], options: SessionOptions, out: Path, log,
             reference: list[np.ndarray] | None = None) -> dict:
    """In-the-wild inputs built from test clips (never trained on): (a) the clip
    retargeted to a Mixamo-named, metre-scaled, Z-up, A-pose, 24 FPS rig
    without fingers, written as BVH and completed through :mod:`complete`;
    (b) the template clip with the legs held at rest. Root Error against the
    clip's ground-truth hands and against the model's completion of the clean
    clip, jerk, hand motion variance, joint limits and NaN checks."""
    from handprior_runtime.engine.complete import complete_bvh_text

    wdir = out / "wild"
    wdir.mkdir(parents=True, exist_ok=True)
    res: dict = {"mixamo_bvh": [], "upper_body_only": []}
    for k, c in enumerate(clips):
        text = to_mixamo_bvh(c.motion, fps=24.0)
        stem = c.name.replace("#", "_")
        (wdir / f"{stem}.mixamo.bvh").write_text(text)
        t0 = time.perf_counter()
        done = complete_bvh_text(engine, text, "mixamo", options)
        secs = time.perf_counter() - t0
        (wdir / f"{stem}.mixamo.completed.bvh").write_text(done)
        rig = build_rig(RigSpec(preset="mixamo", hierarchy=text))
        data = parse_bvh(done, "completed.bvh")
        tm = resample(to_template(bvh_to_motion(data), rig.retargeter), MODEL_FPS)
        hands, body = hand_state(tm), body_features(tm)
        T = min(len(hands), c.num_frames)
        world = world_from_motion(apply_hands(tm, hands))
        entry = {"clip": c.name, "seconds": secs, **_wild_checks(hands[:T], body[:T], c.hands, c.body,
                                                                   reference[k] if reference else None, world[:T])}
        res["mixamo_bvh"].append(entry)
    # (b) upper body only, through engine sessions on the template rig
    half = [EvalClip(c.name, body_features(upper_body_only(c.motion)), c.hands, upper_body_only(c.motion), c.face,
                     c.origin, c.mirrored) for c in clips]
    preds, _ = generate(engine, half, [options.seed], options)
    for k, (c, h) in enumerate(zip(half, preds[0])):
        world = world_hand_positions(h, c)
        entry = {"clip": c.name, **_wild_checks(h, c.body, clips[k].hands, clips[k].body,
                                                   reference[k] if reference else None, world)}
        res["upper_body_only"].append(entry)
    summary = {}
    for key, entries in res.items():
        ok = [e for e in entries if e.get("finite")]
        summary[key] = {
            "clips": len(entries),
            "all_ok": all(e["ok"] for e in entries),
            **{m: float(np.mean([e[m] for e in ok])) if ok else float("nan")
               for m in ("root_err_deg", "root_err_vs_clean_deg", "jerk", "hand_motion_variance_cm2",
                         "gt_hand_motion_variance_cm2", "within_limits") if all(m in e for e in ok)},
            "any_nan": any(not e["finite"] for e in entries),
            "any_frozen": any(e.get("frozen", False) for e in entries),
        }
    res["summary"] = summary
    res["thresholds"] = {"frozen_variance_cm2": FROZEN_VARIANCE_CM2, "limits_ok_fraction": LIMITS_OK_FRACTION}
    write_json(out / "wild.json", res)
    lines = ["# In-the-wild inputs", "",
             "Test clips the model never trained on: (a) retargeted to a Mixamo-named rig (metres, Z up, A-pose rest, "
             "24 FPS, no fingers), written as BVH and completed with `complete.py`; (b) the body cut to the upper half "
             "(legs held at rest), streamed through engine sessions.", "",
             "| Input | Clips | Root Err vs GT (deg) | Root Err vs clean input (deg) | Jerk (cm/frame³) | "
             "Hand motion var. (cm²) [GT] | Within limits | NaN | Frozen | OK |",
             "|---|---:|---:|---:|---:|---:|---:|---|---|---|"]
    for key, name in (("mixamo_bvh", "Mixamo rig BVH"), ("upper_body_only", "Upper body only")):
        s = summary[key]
        lines.append(
            f"| {name} | {s['clips']} | {fmt(s.get('root_err_deg'), '{:.2f}')} | {fmt(s.get('root_err_vs_clean_deg'), '{:.2f}')} | "
            f"{fmt(s.get('jerk'), '{:.4f}')} | {fmt(s.get('hand_motion_variance_cm2'), '{:.2f}')} "
            f"[{fmt(s.get('gt_hand_motion_variance_cm2'), '{:.2f}')}] | {fmt(s.get('within_limits'), '{:.3f}')} | "
            f"{'yes' if s['any_nan'] else 'no'} | {'yes' if s['any_frozen'] else 'no'} | {'yes' if s['all_ok'] else 'NO'} |")
    lines += ["", f"Frozen: hand motion variance (forearm frame) below {FROZEN_VARIANCE_CM2} cm²; limits respected: at least "
              f"{LIMITS_OK_FRACTION:.0%} of hand rotations inside `hand_anatomy.within_limits` (1° slack)."]
    (out / "wild.md").write_text("\n".join(lines) + "\n")
    log(f"wild: mixamo ok={summary['mixamo_bvh']['all_ok']}, upper body ok={summary['upper_body_only']['all_ok']}")
    return res


def world_from_motion(m: Motion) -> np.ndarray:
    """(T, 42, 3) world positions of both hands' 21 joints of a template clip."""
    _, pos = m.fk()
    idx = hand_subtree("left")[0] + hand_subtree("right")[0]
    return pos[:, idx]
