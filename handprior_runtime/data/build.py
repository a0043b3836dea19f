"""`handprior data build`: BVH folders -> memory-mappable training arrays.

Output directory layout (read by :mod:`handprior_runtime.data.dataset`):

    body.npy           (N, 22, 12) float32  raw body state per frame (features.py)
    hands.npy          (N, 32, 6)  float32  hand state per frame
    windows_train.npy  (W,) int64           first frame of each P+L-frame window
    windows_test.npy   (W',) int64
    stats.json         body mean/std over the training frames
    clips.json         per clip: source, frame range, split, labels, which hand
                       parts are captured, generator segments
    manifest.json      sources, counts, hours, licence notes, which parts are
                       captured and which generated

What is captured stays captured: the body and the wrists are always the clip's
own rotations (Bandai-Namco's Hand_L / Hand_R included), and a rig with finger
joints keeps its captured fingers. Only a rig without fingers gets synthetic
fingers (``--synthetic-hands``), generated on its captured body and wrists; a
wrist that the clip never rotates was not captured, and is generated with them.

Frames of all clips are concatenated; a window never crosses a clip boundary.
The split is by clip (8:2, fixed seed) and a mirrored copy always lands in the
split of its original, so no test body is seen mirrored in training.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from handprior_runtime.core.bvh import BvhError
from handprior_runtime.core.features import body_features, body_stats, hand_state, mirror_motion
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.constants import WINDOW_FRAMES  # frames generated per window
from handprior_runtime.core.constants import HISTORY_FRAMES  # hand history given to each window
from handprior_runtime.core.retarget import RetargetError, RigMap, get_rig, load_motion
from handprior_runtime.core.skeleton import FINGER_JOINTS, TEMPLATE
from handprior_runtime.data.anatomy import FIST_CURL, check_fist_curl
from handprior_runtime.data.dataset import DATA_FORMAT
from handprior_runtime.data.labels import clip_labels

SPAN = HISTORY_FRAMES + WINDOW_FRAMES  # 55 consecutive frames per training example
TEST_FRACTION = 0.2  # clip-level 8:2 split (paper sec. 4.1)
SPLIT_SEED = 1234
TEST_STRIDE = 15  # test windows every 0.5 s are plenty for validation

CAPTURED, SYNTHETIC = "captured", "synthetic"
STILL_WRIST_DEG = 0.1  # a wrist that never turns further than this from its mean was not captured


def hands_note(wrists: dict[str, int], fingers: dict[str, int]) -> str:
    """What the hand targets of a build are, in words: counts of clips (mirrors
    included) per source of the wrists and of the fingers."""
    def part(counts: dict[str, int], what: str) -> str:
        if set(counts) == {CAPTURED}:
            return f"{what} are captured (the clips' own rotations)"
        if set(counts) == {SYNTHETIC}:
            return f"{what} are SYNTHETIC"
        return f"{what} are captured in {counts.get(CAPTURED, 0)} clips and SYNTHETIC in {counts.get(SYNTHETIC, 0)}"

    note = f"Body motion is captured. {part(wrists, 'Wrist rotations')}. {part(fingers, 'Finger rotations')}."
    if SYNTHETIC in fingers or SYNTHETIC in wrists:
        note += (
            " SYNTHETIC parts are generated procedurally by handprior_runtime.data.synthetic_hands on the "
            "captured body (and captured wrists), standing in for finger capture until real finger data is imported."
        )
    return note


class DataBuildError(RuntimeError):
    pass


@dataclass
class ClipRecord:
    name: str
    source: str
    start: int
    length: int
    split: str
    mirrored: bool
    wrists: str  # "captured" or "synthetic"
    fingers: str  # "captured" or "synthetic"
    content: str | None = None
    style: str | None = None
    segments: list[dict] = field(default_factory=list)


def find_bvh_files(dirs: list[str | Path]) -> list[Path]:
    files: list[Path] = []
    for d in dirs:
        d = Path(d)
        if d.is_file() and d.suffix.lower() == ".bvh":
            files.append(d)
        elif d.is_dir():
            files.extend(sorted(p for p in d.rglob("*") if p.suffix.lower() == ".bvh"))
        else:
            raise DataBuildError(f"{d}: not a BVH file or a folder")
    return files


def _split_of(name: str) -> str:
    # Hash-based so that a clip's split does not change when other clips are
    # added or removed, and is the same on every machine.
    h = int(hashlib.sha256(f"{SPLIT_SEED}:{name}".encode()).hexdigest()[:8], 16)
    return "test" if (h % 1000) / 1000.0 < TEST_FRACTION else "train"


def _licence_notes(files: list[Path]) -> list[str]:
    seen: dict[Path, str] = {}
    for f in files:
        for parent in list(f.parents)[:3]:
            lic = parent / "LICENSE"
            if lic.is_file() and parent not in seen:
                seen[parent] = lic.read_text(errors="replace").strip().splitlines()[0][:200]
    return [f"{p}: {first}" for p, first in seen.items()]


def build_fist_curl(data_dir: str | Path) -> float:
    """The fist curl a build's synthetic fingers were generated with (its
    manifest's ``generator``); builds from before the setting used curl 1."""
    path = Path(data_dir) / "manifest.json"
    manifest = json.loads(path.read_text()) if path.is_file() else {}
    return float(manifest.get("generator", {}).get("fist_curl", FIST_CURL))


def wrists_captured(motion: Motion) -> bool:
    """Do the clip's wrists turn at all (on the template)? A wrist held at one
    rotation for the whole clip was not animated, so it is no capture to keep."""
    for side in ("left", "right"):
        R = motion.rotations[:, TEMPLATE.index(f"{side}_wrist")]
        mean = np.linalg.svd(R.mean(axis=0))
        mean = mean[0] @ mean[2]
        cos = (np.einsum("ij,tij->t", mean, R) - 1.0) / 2.0
        if np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max() > STILL_WRIST_DEG:
            return True
    return False


def prepare_clip(path: Path, rig: RigMap | str | None, synthetic: bool, seed: int,
                 fist_curl: float = FIST_CURL) -> tuple[Motion, dict, list[dict]]:
    """One clip on the template at 30 FPS with hands: (motion, {"wrists": source,
    "fingers": source}, generator segments). Captured parts are kept as read."""
    motion, rt, _ = load_motion(path, rig)
    if rt.has_fingers:
        return motion, {"wrists": CAPTURED, "fingers": CAPTURED}, []
    if not synthetic:
        missing = [j for j in FINGER_JOINTS if j not in rt.mapping]
        raise RetargetError(
            f"{path}: the rig has no finger joints for {', '.join(missing[:4])}... "
            "(real hands need a finger rig; pass --synthetic-hands to generate them)"
        )
    from handprior_runtime.data.synthetic_hands import synthesize_hands

    content, style = clip_labels(path)
    wrists = CAPTURED if wrists_captured(motion) else SYNTHETIC
    motion, segments = synthesize_hands(motion, content=content, style=style, seed=seed, wrists=wrists,
                                        fist_curl=fist_curl)
    return motion, {"wrists": wrists, "fingers": SYNTHETIC}, [asdict(s) for s in segments]


def _mirror_segments(segments: list[dict]) -> list[dict]:
    swap = {"left": "right", "right": "left"}
    out = []
    for s in segments:
        s = dict(s)
        s["side"] = swap.get(s.get("side"), s.get("side"))
        cap = s.get("caption", "")
        s["caption"] = re.sub(r"\b(left|right)\b", lambda m: swap[m[1]], cap)
        out.append(s)
    return out


def build_dataset(
    bvh_dirs: list[str | Path],
    out_dir: str | Path,
    rig: str | None = None,
    mirror: bool = True,
    synthetic_hands: bool = False,
    skip_bad: bool = False,
    seed: int = 0,
    progress: bool = True,
    fist_curl: float = FIST_CURL,
) -> dict:
    """Build the arrays described in the module docstring; returns the manifest."""
    t0 = time.time()
    try:
        check_fist_curl(fist_curl)
    except ValueError as exc:
        raise DataBuildError(str(exc)) from None
    files = find_bvh_files(bvh_dirs)
    if not files:
        raise DataBuildError(f"no .bvh files under {', '.join(map(str, bvh_dirs))}")
    rig_map = get_rig(rig, ()) if rig not in (None, "auto") else None
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    bodies, hands, clips, bad = [], [], [], []
    cursor = 0
    for i, path in enumerate(tqdm(files, desc="data build", unit="clip", disable=not progress)):
        try:
            motion, parts, segments = prepare_clip(path, rig_map, synthetic_hands, seed=seed * 100003 + i,
                                                    fist_curl=fist_curl)
        except (BvhError, RetargetError) as exc:
            if not skip_bad:
                problem = str(exc) if str(path) in str(exc) else f"{path}: {exc}"  # a rig error names no file
                raise DataBuildError(f"{problem} (pass --skip-bad to skip bad files and report them)") from None
            bad.append({"file": str(path), "error": str(exc)})
            continue
        if motion.num_frames < SPAN:
            bad.append({"file": str(path), "error": f"only {motion.num_frames} frames at 30 FPS, need {SPAN}"})
            continue
        content, style = clip_labels(path)
        split = _split_of(path.stem)
        variants = [(motion, False, segments)]
        if mirror:
            variants.append((mirror_motion(motion), True, _mirror_segments(segments)))
        for m, mirrored, segs in variants:
            bodies.append(body_features(m))
            hands.append(hand_state(m))
            clips.append(
                ClipRecord(
                    name=path.stem + ("#mirror" if mirrored else ""), source=str(path), start=cursor,
                    length=m.num_frames, split=split, mirrored=mirrored, **parts,
                    content=content, style=style, segments=segs,
                )
            )
            cursor += m.num_frames
    if not clips:
        raise DataBuildError("no usable clips: " + "; ".join(b["error"] for b in bad[:5]))

    body = np.concatenate(bodies)
    hand = np.concatenate(hands)
    windows = {"train": [], "test": []}
    for c in clips:
        stride = 1 if c.split == "train" else TEST_STRIDE
        windows[c.split].extend(range(c.start, c.start + c.length - SPAN + 1, stride))
    train_frames = np.concatenate([body[c.start : c.start + c.length] for c in clips if c.split == "train"])
    stats = body_stats(train_frames)

    np.save(out / "body.npy", body)
    np.save(out / "hands.npy", hand)
    for split, starts in windows.items():
        np.save(out / f"windows_{split}.npy", np.asarray(starts, dtype=np.int64))
    (out / "stats.json").write_text(json.dumps({k: v.tolist() for k, v in stats.items()}))
    (out / "clips.json").write_text(json.dumps([asdict(c) for c in clips], indent=1))

    fps = 30.0
    originals = [c for c in clips if not c.mirrored]
    wrist_counts = {k: sum(1 for c in clips if c.wrists == k) for k in sorted({c.wrists for c in clips})}
    finger_counts = {k: sum(1 for c in clips if c.fingers == k) for k in sorted({c.fingers for c in clips})}
    manifest = {
        "format": DATA_FORMAT,
        "sources": [str(Path(d)) for d in bvh_dirs],
        "files": len(files),
        "clips": len(originals),
        "clips_with_mirrors": len(clips),
        "frames": int(body.shape[0]),
        "fps": fps,
        "hours_source": round(sum(c.length for c in originals) / fps / 3600, 4),
        "hours_total": round(body.shape[0] / fps / 3600, 4),
        "split": {
            s: {
                "clips": sum(1 for c in originals if c.split == s),
                "frames": sum(c.length for c in clips if c.split == s),
                "windows": len(windows[s]),
            }
            for s in ("train", "test")
        },
        "window": {"history": HISTORY_FRAMES, "length": WINDOW_FRAMES, "test_stride": TEST_STRIDE},
        "mirrored": mirror,
        "hands": sorted(finger_counts),  # where the fingers come from
        "parts": {"body": CAPTURED, "wrists": wrist_counts, "fingers": finger_counts},  # clips (mirrors included) per source
        "hands_note": hands_note(wrist_counts, finger_counts),
        # The synthetic generator's settings (data/synthetic_hands.py), where it ran.
        **({"generator": {"fist_curl": fist_curl}} if SYNTHETIC in finger_counts else {}),
        "licences": _licence_notes(files),
        "skipped": bad,
        "build_seconds": round(time.time() - t0, 1),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest
