"""`handprior eval --captured DIR`: generated hands against captured ones.

    handprior eval --captured DIR [--model DIR] [--data DIR] [--out DIR]

(the flag is the ``captured`` field of :class:`eval.settings.EvalSettings`;
:func:`run_captured` is what it runs)

Every BVH clip in DIR whose rig has finger joints (any naming the presets or a
rig map know, any frame rate, any rest pose) is completed by the model through
the runtime path a user takes (:func:`engine.complete.complete_bvh_text`, the
clip streamed through one session), and the output is compared with the clip's
own captured rotations, on the clip's own rig (the local rotations its BVH
channels hold, as ``bvhcheck realfingers`` reads them):

- **wrist error**: mean geodesic angle, over frames and both wrists, between
  the generated and the captured wrist rotation;
- **finger error**: the same over the 15 finger joints of each hand;
- where the wrist error lies: the error rotation split into its **twist**
  about the hand's own axis (wrist to middle knuckle: how far the palm is
  turned, pronation and supination) and its **swing** (how far the hand points
  elsewhere: flexion and deviation), and each clip's twist of the wrist about
  the forearm next to the training data's (:func:`forearm_twist_deg`). A rig
  that keeps the forearm's twist in its hand joint (Mixamo) shows the model
  none of it (``retarget``'s docstring), so where such a clip's palms turn away
  from its forearm the model's wrist is off by about that turn;
- next to three baselines that need no model: the **straight wrist** and
  **flat fingers** (identity local rotations: the rig's rest), and the
  training data's **mean hand pose** (each hand joint's mean local rotation
  over its train split, the wrist's relative to the forearm; from ``--data``,
  else the data directory recorded in the checkpoint, else left out);
- **flexion correlation** per hand: the correlation over time of the hand's
  total flexion (sum of its finger joints' angles from rest) with the
  capture's, where the captured flexion moves (standard deviation over time
  above ``MOVING_STD_DEG``); a hand the capture holds still has nothing to
  correlate with, and there the report gives how much the generated one moves;
- a **picture** per clip (``captured/<clip>.png``): captured and generated
  hands side by side, close up, over several frames; and the generated BVH
  (``captured/<clip>.bvh``);
- a **flexion plot** per clip (``captured/<clip>_flexion.png``): each hand's
  total flexion over time, captured, generated and the training data's
  generator on the same body (a generated hand that clenches into a fist and
  stays there shows at a glance);
- the :mod:`hand_stats` table of captured, generated and synthetic fingers
  (the training data's generator run on the same captured bodies).

Writes ``captured.json`` and ``captured.md`` (which states how many clips and
seconds it used) into ``--out``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import BvhData, parse_bvh, read_bvh
from handprior_runtime.core.constants import MODEL_FPS, L
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.skeleton import HAND_JOINTS, TEMPLATE, hand_rot_joints, hand_subtree
from handprior_runtime.data.anatomy import FIST_CURL
from handprior_runtime.eval.metrics import forearm_twist

MOVING_STD_DEG = 10.0  # a hand whose captured total flexion varies less is held still (as bvhcheck)
PICTURE_FRAMES = 6
SIDES = ("left", "right")
BASELINES = ("straight wrist / flat fingers", "training data mean pose")


@dataclass
class CapturedClip:
    """One clip with captured fingers, read through its rig."""

    path: Path
    data: BvhData
    retargeter: object  # core.retarget.Retargeter
    motion: Motion  # the clip on its own skeleton (local rotations), own frame rate

    @property
    def name(self) -> str:
        return self.path.stem

    @property
    def seconds(self) -> float:
        return self.data.num_frames * self.data.frame_time

    def hand_index(self, side: str) -> tuple[int, list[int]]:
        """Rig joint of the wrist and of the 15 finger joints of one hand."""
        m = self.retargeter.mapping
        joints = hand_rot_joints(side)
        return m[joints[0]], [m[j] for j in joints[1:]]


def find_captured_clips(directory: str | Path, rig: str | None = "auto", rig_map: dict | None = None) -> tuple[list[CapturedClip], list[dict]]:
    """The clips of ``directory`` (searched recursively) whose rig has all 30
    finger joints, and the skipped ones with the reason."""
    from handprior_runtime.core.bvh import BvhError
    from handprior_runtime.core.retarget import RetargetError, RigMap, build_retargeter, bvh_to_motion, get_rig

    root = Path(directory)
    if not root.exists():
        raise ValueError(f"{root}: no such folder or file")
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.suffix.lower() == ".bvh")
    clips, skipped = [], []
    for p in files:
        try:
            data = read_bvh(p)
            src = bvh_to_motion(data)
            rig_m = RigMap.from_mapping(rig_map, name=p.stem) if rig_map is not None else get_rig(rig, data.names)
            rt = build_retargeter(src, rig_m)
        except (BvhError, RetargetError, ValueError) as exc:
            skipped.append({"file": str(p), "why": str(exc)})
            continue
        if not rt.has_fingers or any(j not in rt.mapping for j in HAND_JOINTS):
            skipped.append({"file": str(p), "why": "the rig has no finger joints, so nothing captured to compare with"})
            continue
        if data.num_frames < 2:
            skipped.append({"file": str(p), "why": "fewer than 2 frames"})
            continue
        clips.append(CapturedClip(p, data, rt, src))
    if not clips:
        why = "; ".join(f"{Path(s['file']).name}: {s['why']}" for s in skipped[:3]) or "no .bvh files"
        raise ValueError(f"{root}: no clip with captured fingers ({why})")
    return clips, skipped


# --- the comparisons ------------------------------------------------------------------


def _geodesic_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    c = (np.einsum("...ij,...ij->...", A, B) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def total_flexion(R: np.ndarray) -> np.ndarray:
    """(T, J, 3, 3) local finger rotations -> (T,) total angle from rest (deg)."""
    return np.degrees(np.linalg.norm(rot.matrix_to_axis_angle(R), axis=-1)).sum(axis=-1)


def hand_axis(clip: CapturedClip, side: str) -> np.ndarray:
    """Unit direction from the wrist to the middle knuckle in the wrist joint's
    own frame (its rest frame is the world's, as in any BVH rest pose)."""
    from handprior_runtime.core.skeleton import finger_joint_name

    skel = clip.motion.skeleton
    w, knuckle = clip.hand_index(side)[0], clip.retargeter.mapping[finger_joint_name(side, "middle", 1)]
    v, j = np.zeros(3), knuckle
    while j != w:
        v, j = v + skel.offsets[j], skel.parents[j]
    return v / np.linalg.norm(v)


def compare_hands(clip: CapturedClip, rotations: np.ndarray) -> dict:
    """Errors of (T, J, 3, 3) rig-local rotations (generated, or a baseline's)
    against the capture: wrist and finger error (deg), per side and both, and
    the wrist's error split into its twist about the hand's axis and its swing."""
    cap = clip.motion.rotations
    out: dict = {}
    wrist, finger = [], []
    for side in SIDES:
        w, f = clip.hand_index(side)
        we = _geodesic_deg(rotations[:, w], cap[:, w])
        fe = _geodesic_deg(rotations[:, f], cap[:, f])
        out[f"{side}_wrist_err_deg"] = float(we.mean())
        out[f"{side}_finger_err_deg"] = float(fe.mean())
        error, axis = rot.transpose(cap[:, w]) @ rotations[:, w], hand_axis(clip, side)
        out[f"{side}_wrist_twist_err_deg"] = float(np.abs(rot.twist_deg(error, axis)).mean())
        out[f"{side}_wrist_swing_err_deg"] = float(rot.swing_deg(error, axis).mean())
        wrist.append(we.mean())
        finger.append(fe.mean())
    out["wrist_err_deg"] = float(np.mean(wrist))
    out["finger_err_deg"] = float(np.mean(finger))
    return out


def flexion_corr(real: np.ndarray, gen: np.ndarray) -> float:
    """Correlation over time of a generated hand's (T,) total flexion with the
    captured one; 0 for a generated hand held perfectly still."""
    return float(np.corrcoef(real, gen)[0, 1]) if gen.std() > 1e-6 else 0.0


def flexion_agreement(clip: CapturedClip, rotations: np.ndarray) -> dict:
    """Per hand: the captured and generated total flexion's spread over time and,
    where the capture moves, their correlation."""
    out = {}
    for side in SIDES:
        _, f = clip.hand_index(side)
        real, gen = total_flexion(clip.motion.rotations[:, f]), total_flexion(rotations[:, f])
        entry = {"real_std_deg": float(real.std()), "gen_std_deg": float(gen.std()),
                 "real_mean_deg": float(real.mean()), "gen_mean_deg": float(gen.mean()),
                 "moving": bool(real.std() > MOVING_STD_DEG)}
        if entry["moving"]:
            entry["corr"] = flexion_corr(real, gen)
        out[side] = entry
    return out


def forearm_twist_deg(clip: CapturedClip, rotations: np.ndarray) -> dict[str, np.ndarray]:
    """Per side, (T,) signed twist (deg) of the wrist about the forearm on the
    template at 30 FPS: the twist the hand turns beyond what the rig's forearm
    bones carry, the quantity the model generates and the training data holds
    (:func:`training_hand_rotations`)."""
    m = on_template(clip, rotations)
    return {side: forearm_twist(m.rotations[:, TEMPLATE.index(f"{side}_wrist")]) for side in SIDES}


def identity_baseline(clip: CapturedClip) -> np.ndarray:
    """The straight wrist and flat fingers: the rig's rest (identity locals) on the hand joints."""
    R = clip.motion.rotations.copy()
    for side in SIDES:
        w, f = clip.hand_index(side)
        R[:, [w] + f] = np.eye(3)
    return R


def mean_pose_baseline(clip: CapturedClip, mean_local: np.ndarray) -> np.ndarray:
    """The training data's mean hand, (32, 3, 3) template local rotations (the
    wrist relative to its forearm), on every frame, written onto the clip's rig."""
    from handprior_runtime.core.retarget import to_source, to_template

    template = to_template(clip.motion, clip.retargeter)
    template.rotations[:, TEMPLATE.indices(HAND_JOINTS)] = mean_local
    return to_source(template, clip.motion, clip.retargeter, HAND_JOINTS).rotations


def _mean_rotation(R: np.ndarray) -> np.ndarray:
    """(N, J, 3, 3) -> (J, 3, 3): each joint's mean, projected back onto a rotation."""
    u, _, vt = np.linalg.svd(R.mean(axis=0))
    fix = np.ones((len(u), 3))
    fix[:, 2] = np.sign(np.linalg.det(u @ vt))
    return (u * fix[:, None, :]) @ vt


def twist_statistics(R: np.ndarray) -> dict[str, dict[str, float]]:
    """Per side, mean and standard deviation (deg) of the wrist's twist about the
    forearm over (N, 32, 3, 3) template hands (:func:`training_hand_rotations`),
    as :func:`forearm_twist_deg` measures a clip."""
    out = {}
    for side in SIDES:
        t = forearm_twist(R[:, HAND_JOINTS.index(f"{side}_wrist")])
        out[side] = {"mean_deg": float(t.mean()), "std_deg": float(t.std())}
    return out


def training_hand_rotations(data_dir: str | Path, max_frames: int = 20000) -> np.ndarray:
    """(N, 32, 3, 3) hands of the train split of a built data directory, as
    template local rotations: fingers as stored, the wrist relative to its
    forearm (the stored wrist is global in the facing frame; the forearm's
    orientation there comes from the stored body rotations). ``max_frames``
    evenly spaced frames are plenty for a mean."""
    from handprior_runtime.core.kinematics import forward_kinematics
    from handprior_runtime.core.skeleton import BODY_JOINTS

    d = Path(data_dir)
    hands = np.load(d / "hands.npy", mmap_mode="r")
    body = np.load(d / "body.npy", mmap_mode="r")
    clips_file = d / "clips.json"
    rows = np.arange(len(hands))
    if clips_file.is_file():
        train = [np.arange(c["start"], c["start"] + c["length"]) for c in json.loads(clips_file.read_text()) if c.get("split") == "train"]
        rows = np.concatenate(train) if train else rows
    rows = rows[:: max(1, len(rows) // max_frames)]
    R = rot.r6d_to_matrix(np.asarray(hands[rows], dtype=np.float64))  # (N, 32, 3, 3)
    # Body rotations: pelvis relative to the facing frame, the rest local, so FK
    # gives globals in the facing frame, the frame the stored wrists are in.
    parents = [BODY_JOINTS.index(TEMPLATE.names[TEMPLATE.parents[TEMPLATE.index(n)]]) if i else -1
               for i, n in enumerate(BODY_JOINTS)]
    local = rot.r6d_to_matrix(np.asarray(body[rows][..., 6:12], dtype=np.float64))
    g, _ = forward_kinematics(parents, local, np.zeros(local.shape[:-1]))
    for side in SIDES:
        w = HAND_JOINTS.index(f"{side}_wrist")
        R[:, w] = rot.transpose(g[:, BODY_JOINTS.index(f"{side}_elbow")]) @ R[:, w]
    return R


# --- pictures --------------------------------------------------------------------------


def _hand_positions(clip: CapturedClip, rotations: np.ndarray, side: str, frames: list[int]) -> tuple[np.ndarray, list[int]]:
    """Hand joint positions on the template (wrist at the origin, in the
    forearm's frame, so the close-up does not swing with the arm)."""
    from handprior_runtime.core.retarget import to_template

    m = Motion(clip.motion.skeleton, rotations[frames], clip.motion.positions[frames], clip.motion.fps)
    t = to_template(m, clip.retargeter)
    g, p = t.fk()
    members, local_parent = hand_subtree(side, TEMPLATE)
    elbow = TEMPLATE.index(f"{side}_elbow")
    rel = p[:, members] - p[:, members[:1]]
    return np.einsum("fji,fkj->fki", g[:, elbow], rel), local_parent


def draw_clip(clip: CapturedClip, generated: np.ndarray, path: Path, num_frames: int = PICTURE_FRAMES) -> Path:
    """Captured and generated hands side by side, close up: one column per
    frame, rows captured left / generated left / captured right / generated right."""
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    T = clip.motion.num_frames
    frames = [int(f) for f in np.linspace(0, T - 1, num_frames)]
    rows = [(side, label, R) for side in SIDES for label, R in (("captured", clip.motion.rotations), ("generated", generated))]
    fig, axes = plt.subplots(len(rows), len(frames), figsize=(1.7 * len(frames), 1.8 * len(rows)), squeeze=False)
    for r, (side, label, R) in enumerate(rows):
        pos, parents = _hand_positions(clip, R, side, frames)
        scale = float(np.abs(pos).max()) or 1.0
        colour = "#444444" if label == "captured" else ("#d62728" if side == "left" else "#1f77b4")
        for c, f in enumerate(frames):
            ax = axes[r, c]
            xy = pos[c][:, [0, 2]] * (1.0 if side == "left" else -1.0)  # looking down on the back of the hand
            for j, p in enumerate(parents):
                if p >= 0:
                    ax.plot(xy[[p, j], 0], xy[[p, j], 1], color=colour, lw=1.4, solid_capstyle="round")
            side_view = pos[c][:, [0, 1]] * np.array([1.0 if side == "left" else -1.0, 1.0]) + np.array([0.0, -1.15 * scale])
            for j, p in enumerate(parents):
                if p >= 0:
                    ax.plot(side_view[[p, j], 0], side_view[[p, j], 1], color=colour, lw=1.0, alpha=0.6)
            ax.set_aspect("equal")
            ax.set_xlim(-0.4 * scale, 1.1 * scale)
            ax.set_ylim(-2.2 * scale, 0.9 * scale)
            ax.axis("off")
            if r == 0:
                ax.set_title(f"{f / clip.data.fps:.1f} s", fontsize=7)
            if c == 0:
                ax.text(-0.4 * scale, 0.8 * scale, f"{side} {label}", fontsize=7, va="top")
    fig.suptitle(f"{clip.name}: captured (grey) and generated hands, from above and from the side", fontsize=8)
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    """Write a report figure and free it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def hand_flexion(motion: Motion) -> dict[str, np.ndarray]:
    """Per side, (T,) total flexion (deg) of a template clip's hand."""
    return {side: total_flexion(motion.rotations[:, TEMPLATE.indices(hand_rot_joints(side)[1:])]) for side in SIDES}


def draw_flexion(name: str, fps: float, series: dict[str, dict[str, np.ndarray]], path: Path) -> Path:
    """One panel per hand: total flexion over time of each of ``series`` (label ->
    side -> (T,) degrees, on the template at ``fps``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = {"captured": dict(color="#444444", lw=1.6), "synthetic": dict(color="#999999", lw=1.0, ls="--"),
             "generated": dict(color="#d62728", lw=1.4)}
    fig, axes = plt.subplots(1, len(SIDES), figsize=(10, 2.8), sharey=True, squeeze=False)
    for ax, side in zip(axes[0], SIDES):
        for label, per_side in series.items():
            y = per_side[side]
            ax.plot(np.arange(len(y)) / fps, y, label=label, **style.get(label, {}))
        ax.set_title(f"{side} hand", fontsize=9)
        ax.set_xlabel("s")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("total finger flexion (deg)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{name}: total flexion of the 15 finger joints over time", fontsize=9)
    return _save(fig, path)


# --- the whole evaluation ------------------------------------------------------------------


def evaluate_captured(engine, directory: str | Path, out_dir: str | Path, *, options=None,
                      data_dir: str | Path | None = None, rig: str | None = "auto", rig_map: dict | None = None,
                      plots: bool = True, log=print) -> dict:
    """The evaluation of the module docstring with a loaded ``engine``; returns
    (and writes) the captured.json document."""
    from handprior_runtime.engine.complete import complete_bvh_text
    from handprior_runtime.engine.session import SessionOptions
    from handprior_runtime.eval import hand_stats

    t0 = time.perf_counter()
    options = options or SessionOptions()
    out = Path(out_dir)
    (out / "captured").mkdir(parents=True, exist_ok=True)
    clips, skipped = find_captured_clips(directory, rig, rig_map)
    mean_hands, mean_source, train_twist = None, None, None
    fist_curl = FIST_CURL  # the generator's default where no training data is found
    data_dir = data_dir or _recorded_data_dir(engine)
    if data_dir is not None and (Path(data_dir) / "hands.npy").is_file():
        train = training_hand_rotations(data_dir)
        mean_hands, mean_source, train_twist = _mean_rotation(train), str(data_dir), twist_statistics(train)
        from handprior_runtime.data.build import build_fist_curl

        fist_curl = build_fist_curl(data_dir)
    log(f"captured: {len(clips)} clips ({sum(c.seconds for c in clips):.1f} s); {len(skipped)} skipped; "
        f"mean pose from {mean_source or 'nowhere (no training data found)'}")

    per_clip, stats = [], {"captured": [], "generated": [], "synthetic": []}
    for clip in clips:
        text = clip.path.read_text(encoding="utf-8-sig")
        result = complete_bvh_text(engine, text, rig, options, progress=False, path=str(clip.path), joint_map=rig_map)
        (out / "captured" / f"{clip.name}.bvh").write_text(result)
        gen = _rig_rotations(clip, parse_bvh(result, f"{clip.name} (generated)"))
        row = {"clip": clip.name, "frames": clip.data.num_frames, "fps": round(clip.data.fps, 3),
               "seconds": round(clip.seconds, 2), "model": compare_hands(clip, gen),
               "straight wrist / flat fingers": compare_hands(clip, identity_baseline(clip)),
               "flexion": flexion_agreement(clip, gen),
               "forearm_twist": _twist_row(clip, gen)}
        if mean_hands is not None:
            row["training data mean pose"] = compare_hands(clip, mean_pose_baseline(clip, mean_hands))
        motions = {"captured": on_template(clip, clip.motion.rotations), "generated": on_template(clip, gen),
                   "synthetic": synthetic_on(clip, fist_curl)}
        if plots:
            row["picture"] = str(draw_clip(clip, gen, out / "captured" / f"{clip.name}.png"))
            row["flexion_plot"] = str(draw_flexion(clip.name, MODEL_FPS, {k: hand_flexion(m) for k, m in motions.items()},
                                                   out / "captured" / f"{clip.name}_flexion.png"))
        per_clip.append(row)
        for kind, m in motions.items():
            stats[kind].append(hand_stats.hand_statistics(m))
        log(f"  {clip.name}: wrist {row['model']['wrist_err_deg']:.1f} deg (straight "
            f"{row['straight wrist / flat fingers']['wrist_err_deg']:.1f}), fingers {row['model']['finger_err_deg']:.1f} deg "
            f"(flat {row['straight wrist / flat fingers']['finger_err_deg']:.1f})")
    doc = {
        "clips": len(per_clip), "seconds": round(sum(r["seconds"] for r in per_clip), 2),
        "frames": int(sum(r["frames"] for r in per_clip)), "source": str(directory), "skipped": skipped,
        "options": {k: getattr(options, k) for k in ("commit", "steps", "sampler", "guidance", "history_weight", "seed")},
        # The student that ran where the sampler picked it (None: the prior alone).
        "student": None if getattr(engine, "student", None) is None else engine.student.source,
        "mean_pose_from": mean_source, "synthetic_fist_curl": fist_curl, "training_twist": train_twist,
        "per_clip": per_clip, "overall": _overall(per_clip),
        "hand_stats": {k: hand_stats.pooled(v) for k, v in stats.items()},
        "seconds_taken": round(time.perf_counter() - t0, 1),
    }
    (out / "captured.json").write_text(json.dumps(doc, indent=1))
    (out / "captured.md").write_text(captured_markdown(doc))
    log(f"wrote {out / 'captured.md'} and {out / 'captured.json'} ({doc['seconds_taken']} s)")
    return doc


# The first window's worth of template frames (30 FPS): the model's wrist from the body
# alone, before its own history feeds back (a bias there is the body's reading, not drift).
FIRST_FRAMES = L


def _twist_row(clip: CapturedClip, generated: np.ndarray) -> dict:
    captured, made = forearm_twist_deg(clip, clip.motion.rotations), forearm_twist_deg(clip, generated)
    return {side: {"captured_deg": float(captured[side].mean()), "generated_deg": float(made[side].mean()),
                   "generated_first_deg": float(made[side][:FIRST_FRAMES].mean()),
                   "generated_last_deg": float(made[side][-FIRST_FRAMES:].mean())} for side in SIDES}


def _recorded_data_dir(engine) -> str | None:
    meta = getattr(getattr(engine, "loaded", None), "meta", None) or {}
    training = meta.get("training", {}) if isinstance(meta, dict) else {}
    return training.get("data_dir") if isinstance(training, dict) else None


def _rig_rotations(clip: CapturedClip, generated: BvhData) -> np.ndarray:
    """(T, J, 3, 3) local rotations of the clip's joints in the generated BVH
    (the same rig: body channels verbatim, hand joints written)."""
    from handprior_runtime.core.retarget import bvh_to_motion

    m = bvh_to_motion(generated)
    if generated.num_frames != clip.data.num_frames:
        raise ValueError(f"{clip.name}: the completion has {generated.num_frames} frames, the clip {clip.data.num_frames}")
    index = [generated.names.index(n) for n in clip.data.names]
    return m.rotations[:, index]


def on_template(clip: CapturedClip, rotations: np.ndarray) -> Motion:
    """The clip with ``rotations`` on its own rig, retargeted onto the template at 30 FPS."""
    from handprior_runtime.core.retarget import resample, to_template

    m = Motion(clip.motion.skeleton, rotations, clip.motion.positions, clip.motion.fps)
    return resample(to_template(m, clip.retargeter))


def synthetic_on(clip: CapturedClip, fist_curl: float = FIST_CURL) -> Motion:
    """The training data's generator (with its build's ``fist_curl``) on the
    clip's captured body and wrists."""
    from handprior_runtime.data.synthetic_hands import synthesize_hands

    return synthesize_hands(on_template(clip, clip.motion.rotations), seed=0, fist_curl=fist_curl)[0]


def _overall(rows: list[dict]) -> dict:
    """Frame-weighted means over clips, per method; flexion correlations pooled per moving hand."""
    w = np.array([r["frames"] for r in rows], dtype=np.float64)
    out = {}
    for method in ("model", *BASELINES):
        have = [r for r in rows if method in r]
        if have:
            ww = np.array([r["frames"] for r in have], dtype=np.float64)
            out[method] = {k: float(np.average([r[method][k] for r in have], weights=ww)) for k in ("wrist_err_deg", "finger_err_deg")}
    corrs = [h["corr"] for r in rows for h in r["flexion"].values() if h["moving"]]
    held = [h["gen_std_deg"] for r in rows for h in r["flexion"].values() if not h["moving"]]
    out["flexion_corr_mean"] = float(np.mean(corrs)) if corrs else None
    out["flexion_corr_min"] = float(np.min(corrs)) if corrs else None
    out["moving_hands"], out["held_hands"] = len(corrs), len(held)
    out["held_hands_gen_std_deg"] = float(np.mean(held)) if held else None
    out["frames"] = int(w.sum())
    return out


def _cell(row: dict, method: str, key: str) -> str:
    return f"{row[method][key]:.1f}" if method in row else "–"


def captured_markdown(doc: dict) -> str:
    """The report: per clip and overall errors against the baselines, flexion
    correlations, pictures, the hand statistics table."""
    from handprior_runtime.eval.hand_stats import stats_table

    o = doc["overall"]
    lines = [
        "# Generated hands against captured ones",
        "",
        f"{doc['clips']} clips, {doc['seconds']:.1f} s ({doc['frames']} frames) with captured fingers from "
        f"`{doc['source']}`; {len(doc['skipped'])} skipped. Sampler: "
        + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in doc["options"].items())
        + f". Errors are mean geodesic angles (degrees) between local rotations on each clip's own rig. "
        f"Mean pose: {('the train split of `' + doc['mean_pose_from'] + '`') if doc['mean_pose_from'] else 'no training data found, left out'}.",
        "",
        "| clip | s | wrist: model | straight wrist | mean pose | fingers: model | flat fingers | mean pose | flexion corr L / R |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    base, mean = "straight wrist / flat fingers", "training data mean pose"
    for r in doc["per_clip"]:
        corr = " / ".join(f"{h['corr']:.2f}" if h["moving"] else f"held (gen std {h['gen_std_deg']:.0f})"
                          for h in (r["flexion"]["left"], r["flexion"]["right"]))
        lines.append(f"| {r['clip']} | {r['seconds']:.1f} | {_cell(r, 'model', 'wrist_err_deg')} | {_cell(r, base, 'wrist_err_deg')} | "
                     f"{_cell(r, mean, 'wrist_err_deg')} | {_cell(r, 'model', 'finger_err_deg')} | {_cell(r, base, 'finger_err_deg')} | "
                     f"{_cell(r, mean, 'finger_err_deg')} | {corr} |")
    lines.append(f"| **all** | {doc['seconds']:.1f} | **{o['model']['wrist_err_deg']:.1f}** | {o[base]['wrist_err_deg']:.1f} | "
                 f"{o[mean]['wrist_err_deg']:.1f} | **{o['model']['finger_err_deg']:.1f}** | {o[base]['finger_err_deg']:.1f} | "
                 f"{o[mean]['finger_err_deg']:.1f} | mean {o['flexion_corr_mean']:.2f}, min {o['flexion_corr_min']:.2f} "
                 f"({o['moving_hands']} moving hands) |" if mean in o and o["flexion_corr_mean"] is not None else
                 f"| **all** | {doc['seconds']:.1f} | **{o['model']['wrist_err_deg']:.1f}** | {o[base]['wrist_err_deg']:.1f} | – | "
                 f"**{o['model']['finger_err_deg']:.1f}** | {o[base]['finger_err_deg']:.1f} | – | "
                 + (f"mean {o['flexion_corr_mean']:.2f} ({o['moving_hands']} moving hands) |" if o["flexion_corr_mean"] is not None else "no moving hands |"))
    lines += [
        "",
        f"Flexion correlation: over time, of a hand's total finger flexion with the capture's, for hands whose captured "
        f"flexion varies (std > {MOVING_STD_DEG:.0f} deg); a held hand has nothing to correlate with, and its "
        "generated std says whether the generated hand holds still too.",
        "",
        *_wrist_split_lines(doc),
        "",
        "## How the hands move (on the template, 30 FPS)",
        "",
        "Synthetic: the training data's procedural fingers, generated on the same captured bodies and wrists"
        f" (fist curl {doc.get('synthetic_fist_curl', FIST_CURL):g}, as in the build).",
        "",
        stats_table([(k, v) for k, v in doc["hand_stats"].items()]),
        "",
        "## Pictures",
        "",
    ]
    for r in doc["per_clip"]:
        lines += [f"![{r['clip']}](captured/{Path(r[k]).name})" for k in ("picture", "flexion_plot") if k in r]
    if doc["skipped"]:
        lines += ["", "## Skipped", ""] + [f"- `{s['file']}`: {s['why']}" for s in doc["skipped"]]
    return "\n".join(lines) + "\n"


def _wrist_split_lines(doc: dict) -> list[str]:
    """The wrist error's twist / swing split per hand, and the twist about the forearm."""
    base, mean = BASELINES
    tt = doc.get("training_twist")
    lines = [
        "## Where the wrist error lies",
        "",
        "The wrist error's rotation split into its twist about the hand's axis (wrist to middle knuckle: the palm "
        "turned) and its swing (the hand pointing elsewhere), mean degrees; and the wrist's mean twist about the "
        "forearm on the template (deg, the same sign for mirror-image arms), captured, generated and over the "
        "training data (mean ± std). A rig that keeps the forearm's twist in its hand shows the model none of it, "
        "so where such a clip's palms turn away from the forearm, the model's wrist is off by about that turn. "
        "The generated twist is "
        f"also given over the first and the last {FIRST_FRAMES} frames (1.5 s): the first from the body alone, "
        "before the model's own history feeds back.",
        "",
        "| clip | hand | model: twist / swing | straight: twist / swing | mean pose: twist / swing | "
        "twist about the forearm: captured | generated (first / last 1.5 s) | training data |",
        "|---|---|---|---|---|---:|---:|---:|",
    ]
    for r in doc["per_clip"]:
        for side in SIDES:
            cells = [f"{r[m][f'{side}_wrist_twist_err_deg']:.1f} / {r[m][f'{side}_wrist_swing_err_deg']:.1f}"
                     if m in r else "–" for m in ("model", base, mean)]
            tw = r["forearm_twist"][side]
            train = f"{tt[side]['mean_deg']:.1f} ± {tt[side]['std_deg']:.1f}" if tt else "–"
            ends = (f" ({tw['generated_first_deg']:.0f} / {tw['generated_last_deg']:.0f})"
                    if "generated_first_deg" in tw else "")
            lines.append(f"| {r['clip']} | {side} | {' | '.join(cells)} | {tw['captured_deg']:.1f} | "
                         f"{tw['generated_deg']:.1f}{ends} | {train} |")
    return lines


# --- command line -----------------------------------------------------------------------


def run_captured(model_dir: str | Path | None, captured_dir: str | Path, out_dir: str | Path, *,
                 data_dir: str | Path | None = None, options=None, device: str = "auto", threads: int = 1,
                 plots: bool = True, log=print, precision: str = "float32", student: str | None = None) -> dict:
    """Load the model (the bundled one unless ``model_dir``; its student: ``student``, as
    ``EngineConfig.student`` takes it) and run :func:`evaluate_captured`."""
    import torch
    from threadpoolctl import threadpool_limits

    from handprior_runtime.engine.core import EngineConfig, load_engine

    prev = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        with threadpool_limits(limits=threads):
            engine = load_engine(model_dir, EngineConfig(device=device, precision=precision, student=student))
            return evaluate_captured(engine, captured_dir, out_dir, options=options, data_dir=data_dir, plots=plots, log=log)
    finally:
        torch.set_num_threads(prev)
