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

A window has several captions (:func:`window_caption_variants`), and adapter
training draws one of them each step: the full caption above, the behaviour
without the labels, and the hand state alone as the attribute functions
measure it on that window, in one of a few phrasings. A sentence embedding of
the full caption is dominated by the action and the labels ("runs ...; run,
active"), so a prompt that only names the hands ("tight fists") lands near
captions of every hand state; the hand-state caption ties such a prompt to the
hands it names.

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
import torch

from handprior_runtime.data import attributes as attr

MAX_CAPTION_CHARS = 200
# Raw fist tightness (attributes.fist_raw) thresholds of the hand-state words,
# read off the generator's poses: flat/open/splayed < 0.03, relaxed ~0.1,
# loose fist ~0.35, fist > 0.5.
_FIST_WORDS = ((0.45, "clenched in a fist"), (0.25, "curled"), (0.05, "relaxed"), (-1.0, "open"))
_SPREAD_DEG = 10.0  # mean adjacent-finger angle above which an open hand reads as spread
# Other phrasings of each hand-state word, for the hand-state-only captions.
_STATE_PHRASES: dict[str, tuple[str, ...]] = {
    "clenched in a fist": ("clenched in a fist", "balled into a tight fist", "making a fist"),
    "curled": ("curled", "with the fingers half bent", "loosely curled"),
    "relaxed": ("relaxed", "resting loosely", "at ease"),
    "open": ("open", "flat and open", "with straight fingers"),
    "open, fingers spread": ("open, fingers spread", "with the fingers spread wide", "splayed open"),
}
VARIANTS = 3  # captions per window: full, behaviour only, hand state only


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


def _state_codes(fist: np.ndarray, spread: np.ndarray) -> np.ndarray:
    """Raw fist tightness and spread (..., 2) -> index into :data:`STATE_WORDS` per hand."""
    code = np.full(fist.shape, len(_FIST_WORDS) - 1, dtype=np.int64)  # "open"
    for i in reversed(range(len(_FIST_WORDS) - 1)):
        code[fist > _FIST_WORDS[i][0]] = i
    code[(code == len(_FIST_WORDS) - 1) & (spread > _SPREAD_DEG)] = len(_FIST_WORDS)
    return code


STATE_WORDS = tuple(w for _, w in _FIST_WORDS) + ("open, fingers spread",)


def hand_state_words(hands: np.ndarray) -> list[str]:
    """(T, 32, 6) hand states -> per side (left, right) a hand-state phrase from the attributes."""
    return [STATE_WORDS[c] for c in hand_state_classes(hands[None])[0]]


def hand_state_classes(hands: np.ndarray | torch.Tensor) -> np.ndarray:
    """(B, T, 32, 6) windows -> (B, 2) index into :data:`STATE_WORDS` per window and hand."""
    if not isinstance(hands, torch.Tensor):  # a copy: the data build's arrays are read-only maps
        hands = torch.from_numpy(np.array(hands, dtype=np.float32))
    fist = attr.window_attribute("fist", hands).numpy()
    spread = attr.window_attribute("spread", hands).numpy()
    return _state_codes(fist, spread)


def hand_state_phrase(words: list[str], phrasing: int = 0) -> str:
    """Per side (left, right) hand-state words -> one caption of the hands alone,
    in the ``phrasing``-th of each word's phrasings (wrapping around)."""
    lw, rw = (_STATE_PHRASES[w][phrasing % len(_STATE_PHRASES[w])] for w in words)
    return f"both hands {lw}" if lw == rw else f"the left hand {lw}, the right hand {rw}"


def _segment_for(segments: list[dict], side: str, a: int, b: int) -> dict | None:
    best, best_overlap = None, 0
    for s in segments:
        if s.get("side") not in (side, "both"):
            continue
        overlap = min(b, s["end"]) - max(a, s["start"])
        if overlap > best_overlap:
            best, best_overlap = s, overlap
    return best


def behaviour_phrase(clip: dict, a: int, b: int, words: list[str] | None) -> str:
    """Hand behaviour over clip frames [a, b): the recorded segments, else the measured
    hand-state ``words`` (per side, :func:`hand_state_words`)."""
    segs = clip.get("segments") or []
    if segs:
        left, right = _segment_for(segs, "left", a, b), _segment_for(segs, "right", a, b)
        if left is not None and left is right:  # one 'both' segment
            return left["caption"]
        captions = [s["caption"] for s in (right, left) if s is not None]
        if captions:
            return ", and ".join(dict.fromkeys(captions))
    if words is None:
        return "hands in a neutral rest"
    return hand_state_phrase(words)


def window_gestures(data_dir: str | Path, window_starts: np.ndarray, window_frames: int) -> list[frozenset[str]]:
    """Per window (global first frame), the gestures the generator recorded for either hand
    (clips.json segments covering at least half of it; empty for clips without segments)."""
    clips = sorted(json.loads((Path(data_dir) / "clips.json").read_text()), key=lambda c: c["start"])
    starts = _clip_starts(clips)
    out = []
    for w0 in np.asarray(window_starts, dtype=np.int64).tolist():
        clip = _clip_of(clips, starts, w0)
        a = w0 - clip["start"]
        b = a + window_frames
        out.append(frozenset(s["gesture"] for s in clip.get("segments") or []
                             if "gesture" in s and min(b, s["end"]) - max(a, s["start"]) >= window_frames / 2))
    return out


def clips_with_gestures(data_dir: str | Path, gestures: tuple[str, ...], split: str | None = None) -> set[str]:
    """Names of the clips (of ``split``) for which the generator recorded one of ``gestures``
    for either hand (clips.json segments)."""
    return {c["name"] for c in json.loads((Path(data_dir) / "clips.json").read_text())
            if (split is None or c.get("split") == split)
            and any(s.get("gesture") in gestures for s in c.get("segments") or [])}


def _clip_starts(clips: list[dict]) -> np.ndarray:
    """The first frames of ``clips`` (sorted by start), for :func:`_clip_of`: built once per call, not per window."""
    return np.array([c["start"] for c in clips])


def _clip_of(clips: list[dict], starts: np.ndarray, frame: int) -> dict:
    i = int(np.searchsorted(starts, frame, side="right")) - 1
    if i < 0 or frame >= clips[i]["start"] + clips[i]["length"]:
        raise ValueError(f"frame {frame} lies in no clip of clips.json")
    return clips[i]


def window_captions(data_dir: str | Path, starts: np.ndarray, history_frames: int, window_frames: int,
                    user_captions: list[UserCaption] | None = None) -> list[str]:
    """One caption per window start (global frame of its history's first frame): the full one."""
    return [v[0] for v in window_caption_variants(data_dir, starts, history_frames, window_frames,
                                                  user_captions=user_captions)]


def window_caption_variants(data_dir: str | Path, starts: np.ndarray, history_frames: int, window_frames: int,
                            user_captions: list[UserCaption] | None = None) -> list[tuple[str, ...]]:
    """:data:`VARIANTS` captions per window start: the full caption (behaviour; labels),
    the behaviour alone and the measured hand state alone (its phrasing chosen by
    the window's frame, so every phrasing occurs). A user caption is all three."""
    data_dir = Path(data_dir)
    all_clips = sorted(json.loads((data_dir / "clips.json").read_text()), key=lambda c: c["start"])
    hands_arr = np.load(data_dir / "hands.npy", mmap_mode="r", allow_pickle=False)
    by_clip: dict[str, list[UserCaption]] = {}
    for u in user_captions or []:
        by_clip.setdefault(u.clip, []).append(u)
    w0s = np.asarray(starts, dtype=np.int64) + history_frames
    # Every window's hands measured in batches (one FK per 256 windows, not per window).
    codes = np.zeros((0, 2), np.int64)
    if len(w0s):
        codes = np.concatenate([
            hand_state_classes(np.stack([hands_arr[w : w + window_frames] for w in w0s[i : i + 256]]))
            for i in range(0, len(w0s), 256)])
    clip_starts = _clip_starts(all_clips)
    out = []
    for w0, code in zip(w0s.tolist(), codes):
        clip = _clip_of(all_clips, clip_starts, w0)
        a, b = w0 - clip["start"], w0 - clip["start"] + window_frames
        user = [u for u in by_clip.get(clip["name"], []) if min(b, u.end) - max(a, u.start) >= window_frames / 2]
        if user:
            out.append((user[0].text,) * VARIANTS)
            continue
        words = [STATE_WORDS[c] for c in code]
        behaviour = behaviour_phrase(clip, a, b, None if clip.get("segments") else words)
        labels = label_phrase(clip.get("content"), clip.get("style"))
        full = f"{behaviour}; {labels}" if labels else behaviour
        out.append((full, behaviour, hand_state_phrase(words, phrasing=w0)))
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
