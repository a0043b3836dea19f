"""Text captions of training windows (paper 3.6, weakly supervised text control).

A window's caption joins what the data itself says about it:

- the hand behaviour: the hand segments the synthetic generator recorded in
  clips.json (gesture and pose per side, already phrased with the paper's hand
  verbs: waves, points, punches, clenched, spread, relaxed, flat, cupped, ...);
  for a clip without recorded segments (captured hands) it is computed from
  the hand states with the attribute functions (clenched / curled / relaxed /
  open / spread);
- the clip's labels: content and style (Bandai-Namco cfg/*_label.txt names,
  resolved by data/build.py), e.g. "wave right hand, angry".

User captions (:func:`load_user_captions`) come from a JSONL file, one object a
line: ``{"clip": "<clip name in clips.json>", "start": <frame>, "end": <frame>,
"text": "<caption>"}`` (frames of that clip, ``end`` exclusive); a user caption
covering at least half of a window replaces the generated one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handprior_runtime.data import attributes as attr

MAX_CAPTION_CHARS = 200
# Raw fist tightness (attributes.fist_raw) thresholds of the hand-state words,
# read off the generator's poses: flat/open/splayed < 0.03, relaxed ~0.1,
# loose fist ~0.35, fist > 0.5.
_FIST_WORDS = ((0.45, "clenched in a fist"), (0.25, "curled"), (0.05, "relaxed"), (-1.0, "open"))
_SPREAD_DEG = 10.0  # mean adjacent-finger angle above which an open hand reads as spread


class CaptionError(ValueError):
    """A user caption file or entry is invalid."""


@dataclass(frozen=True)
class UserCaption:
    clip: str
    start: int
    end: int
    text: str


def label_phrase(content: str | None, style: str | None) -> str:
    """``("wave-right-hand", "angry")`` -> ``"wave right hand, angry"``."""
    parts = [p.replace("-", " ").replace("_", " ") for p in (content, style) if p]
    return ", ".join(parts)


def hand_state_words(hands: np.ndarray) -> list[str]:
    """(T, 32, 6) hand states -> per side (left, right) a hand-state phrase from the attributes."""
    fist = attr.window_attribute("fist", hands).numpy()
    spread = attr.window_attribute("spread", hands).numpy()
    out = []
    for side in range(2):
        word = next(w for thr, w in _FIST_WORDS if fist[side] > thr)
        if word == "open" and spread[side] > _SPREAD_DEG:
            word = "open, fingers spread"
        out.append(word)
    return out


def _segment_for(segments: list[dict], side: str, a: int, b: int) -> dict | None:
    best, best_overlap = None, 0
    for s in segments:
        if s.get("side") not in (side, "both"):
            continue
        overlap = min(b, s["end"]) - max(a, s["start"])
        if overlap > best_overlap:
            best, best_overlap = s, overlap
    return best


def behaviour_phrase(clip: dict, a: int, b: int, hands: np.ndarray | None) -> str:
    """Hand behaviour over clip frames [a, b): the recorded segments, else the attribute words."""
    segs = clip.get("segments") or []
    if segs:
        left, right = _segment_for(segs, "left", a, b), _segment_for(segs, "right", a, b)
        if left is not None and left is right:  # one 'both' segment
            return left["caption"]
        captions = [s["caption"] for s in (right, left) if s is not None]
        if captions:
            return ", and ".join(dict.fromkeys(captions))
    if hands is None:
        return "hands in a neutral rest"
    lw, rw = hand_state_words(hands)
    return f"both hands {lw}" if lw == rw else f"the left hand {lw}, the right hand {rw}"


def _clip_of(clips: list[dict], frame: int) -> dict:
    starts = np.array([c["start"] for c in clips])
    i = int(np.searchsorted(starts, frame, side="right")) - 1
    if i < 0 or frame >= clips[i]["start"] + clips[i]["length"]:
        raise ValueError(f"frame {frame} lies in no clip of clips.json")
    return clips[i]


def window_captions(data_dir: str | Path, starts: np.ndarray, history_frames: int, window_frames: int,
                    clips: list[dict] | None = None, user_captions: list[UserCaption] | None = None) -> list[str]:
    """One caption per window start (global frame of its history's first frame)."""
    data_dir = Path(data_dir)
    all_clips = sorted(json.loads((data_dir / "clips.json").read_text()), key=lambda c: c["start"])
    hands_arr = np.load(data_dir / "hands.npy", mmap_mode="r", allow_pickle=False)
    by_clip: dict[str, list[UserCaption]] = {}
    for u in user_captions or []:
        by_clip.setdefault(u.clip, []).append(u)
    out = []
    for s in np.asarray(starts, dtype=np.int64):
        w0 = int(s) + history_frames
        clip = _clip_of(all_clips, w0)
        a, b = w0 - clip["start"], w0 - clip["start"] + window_frames
        user = [u for u in by_clip.get(clip["name"], []) if min(b, u.end) - max(a, u.start) >= window_frames / 2]
        if user:
            out.append(user[0].text)
            continue
        hands = None if clip.get("segments") else np.asarray(hands_arr[w0 : w0 + window_frames])
        behaviour = behaviour_phrase(clip, a, b, hands)
        labels = label_phrase(clip.get("content"), clip.get("style"))
        out.append(f"{behaviour}; {labels}" if labels else behaviour)
    return out


def load_user_captions(path: str | Path, data_dir: str | Path) -> list[UserCaption]:
    """Parse and validate a user caption JSONL file against the clips of ``data_dir``."""
    path = Path(path)
    if not path.is_file():
        raise CaptionError(f"{path}: no such caption file")
    clips = {c["name"]: c for c in json.loads((Path(data_dir) / "clips.json").read_text())}
    out = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}:{n}"
        try:
            doc = json.loads(line)
        except ValueError as e:
            raise CaptionError(f"{where}: not valid JSON ({e})") from None
        if not isinstance(doc, dict):
            raise CaptionError(f"{where}: expected an object with clip, start, end, text")
        missing = [k for k in ("clip", "start", "end", "text") if k not in doc]
        if missing:
            raise CaptionError(f"{where}: missing {', '.join(missing)}")
        extra = sorted(set(doc) - {"clip", "start", "end", "text"})
        if extra:
            raise CaptionError(f"{where}: unknown field(s) {', '.join(extra)}")
        clip = doc["clip"]
        if clip not in clips:
            raise CaptionError(f"{where}: no clip named {clip!r} in {data_dir}/clips.json")
        start, end = doc["start"], doc["end"]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (start, end)):
            raise CaptionError(f"{where}: start and end must be integer frames, got {start!r}, {end!r}")
        length = clips[clip]["length"]
        if not 0 <= start < end <= length:
            raise CaptionError(f"{where}: frame range [{start}, {end}) is outside clip {clip!r} (0..{length}) or empty")
        text = doc["text"]
        if not isinstance(text, str) or not text.strip():
            raise CaptionError(f"{where}: text must be a non-empty string")
        text = " ".join(text.split())
        if len(text) > MAX_CAPTION_CHARS:
            raise CaptionError(f"{where}: text has {len(text)} characters; at most {MAX_CAPTION_CHARS}")
        out.append(UserCaption(clip, start, end, text))
    return out
