"""Read and write Biovision Hierarchy (BVH) motion files using only numpy.

Format
------
A BVH file has a skeleton section and a motion section::

    HIERARCHY
    ROOT Hips
    {
        OFFSET 0 0 0
        CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
        JOINT mixamorig:Spine
        {
            OFFSET 0 10 0
            CHANNELS 3 Zrotation Xrotation Yrotation
            End Site
            {
                OFFSET 0 5 0
            }
        }
    }
    MOTION
    Frames: 2
    Frame Time: 0.0333333
    <C numbers>          one line per frame; C is the total channel count and the
    <C numbers>          columns follow the CHANNELS in hierarchy (depth-first) order

The hierarchy is free-form: whitespace is free and tokens may be split across lines.
A joint name is any token without whitespace (so Mixamo's ``mixamorig:LeftHand`` works).
Keywords and channel names are matched case-insensitively; channel names are stored
in canonical form (``Xposition`` ... ``Zrotation``). A joint may have any number of
distinct channels in any order. Rotation channels are Euler angles in degrees, applied
in the order listed (``rotation_order`` gives e.g. ``'ZXY'``). Each motion line must
hold exactly C numbers, and ``Frames`` must equal the number of lines present.

Position-channel convention
---------------------------
Where a joint has position channels, their values *replace* its OFFSET as the joint's
local translation; they are not added to it. Most exporters mean this, and the
Bandai-Namco dataset needs it: all its joints carry 6 channels, and the child joints'
position channels equal their offsets. If a joint has only some position channels,
the missing axes keep their OFFSET values.

Any malformed input raises :class:`BvhError`, which names the file and the 1-based line.
"""

from __future__ import annotations

import math
import re
import os
from dataclasses import dataclass, replace

import numpy as np

__all__ = ["BvhError", "BvhJoint", "BvhData", "parse_bvh", "read_bvh", "format_bvh",
           "write_bvh", "add_joint"]

CHANNEL_NAMES: tuple[str, ...] = ("Xposition", "Yposition", "Zposition",
                                  "Xrotation", "Yrotation", "Zrotation")
_CANONICAL = {c.lower(): c for c in CHANNEL_NAMES}
_AXIS = {"X": 0, "Y": 1, "Z": 2}
# Braces are tokens of their own even when glued ('Hips{', '}}'), as some exporters write.
_TOKEN = re.compile(r"[{}]|[^\s{}]+")
# Tokens that can never be a channel name; seeing one inside a CHANNELS list means the
# declared count is too large, not that the channel name is unknown.
_STRUCTURAL = {"{", "}", "JOINT", "END", "ROOT", "MOTION", "OFFSET", "CHANNELS", "HIERARCHY"}


class BvhError(ValueError):
    """Malformed BVH input; ``str(err)`` reads ``"<path> line <n>: <what was expected/found>"``."""

    def __init__(self, path: str, line: int | None, message: str) -> None:
        self.path, self.line, self.message = path, line, message
        where = path if line is None else f"{path} line {line}"
        super().__init__(f"{where}: {message}")

    # Default pickling would call __init__ with the formatted text alone (e.g. when a
    # DataLoader worker re-raises it), so pass the three fields instead.
    def __reduce__(self) -> tuple[type, tuple[str, int | None, str]]:
        return (type(self), (self.path, self.line, self.message))


def _vec3(value: object, what: str) -> np.ndarray:
    arr = np.array(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ValueError(f"{what} must be 3 finite numbers, got {value!r}")
    return arr


@dataclass(eq=False)  # eq=False: element-wise array comparison has no single truth value
class BvhJoint:
    name: str
    parent: int
    offset: np.ndarray
    channels: tuple[str, ...] = ()
    end_site: np.ndarray | None = None

    def __post_init__(self) -> None:
        # The reader splits tokens at whitespace and braces, so such names could not round-trip.
        if not self.name or any(c.isspace() or c in "{}" for c in self.name):
            raise ValueError(f"joint name must be non-empty, without whitespace or braces: {self.name!r}")
        self.parent = int(self.parent)
        self.offset = _vec3(self.offset, f"offset of joint {self.name!r}")
        canon = []
        for ch in self.channels:
            c = _CANONICAL.get(str(ch).lower())
            if c is None or c in canon:
                raise ValueError(f"joint {self.name!r}: invalid or repeated channel {ch!r}")
            canon.append(c)
        self.channels = tuple(canon)
        if self.end_site is not None:
            self.end_site = _vec3(self.end_site, f"End Site of joint {self.name!r}")


@dataclass(eq=False)
class BvhData:
    joints: list[BvhJoint]
    frame_time: float
    motion: np.ndarray

    def __post_init__(self) -> None:
        self.frame_time = float(self.frame_time)
        if not (math.isfinite(self.frame_time) and self.frame_time > 0):
            raise ValueError(f"frame_time must be a positive number, got {self.frame_time!r}")
        num_channels = sum(len(j.channels) for j in self.joints)
        self.motion = np.asarray(self.motion, dtype=np.float64)
        if self.motion.ndim != 2 or self.motion.shape[1] != num_channels:
            raise ValueError(f"motion must have shape (T, {num_channels}), got {self.motion.shape}")
        # The writer emits joints in list order, so each joint must be a child of the
        # previous joint or of one of its ancestors (a valid depth-first order).
        chain: list[int] = []
        seen: set[str] = set()
        for i, joint in enumerate(self.joints):
            if joint.name in seen:
                raise ValueError(f"duplicate joint name {joint.name!r}")
            seen.add(joint.name)
            if joint.parent == -1:
                chain = [i]
                continue
            if joint.parent not in chain:
                raise ValueError(f"joint {i} ({joint.name!r}) has parent {joint.parent}, which is "
                                 "not an earlier joint on the current depth-first path")
            del chain[chain.index(joint.parent) + 1:]
            chain.append(i)

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> np.ndarray:
        return np.array([j.parent for j in self.joints], dtype=np.int64)

    @property
    def offsets(self) -> np.ndarray:
        return np.array([j.offset for j in self.joints], dtype=np.float64).reshape(-1, 3)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    def channel_slices(self) -> list[slice]:
        out, col = [], 0
        for j in self.joints:
            out.append(slice(col, col + len(j.channels)))
            col += len(j.channels)
        return out

    def rotation_order(self, j: int) -> str:
        return "".join(c[0] for c in self.joints[j].channels if c.endswith("rotation"))

    def _layout(self) -> tuple[np.ndarray, ...]:
        """(column, joint, slot) index arrays for rotation channels, then for position channels.

        A rotation's slot is its rank among the joint's rotation channels (its own Euler
        order); a position's slot is its axis (x=0, y=1, z=2).
        """
        rot: list[tuple[int, int, int]] = []
        pos: list[tuple[int, int, int]] = []
        col = 0
        for j, joint in enumerate(self.joints):
            rank = 0
            for ch in joint.channels:
                if ch.endswith("rotation"):
                    rot.append((col, j, rank))
                    rank += 1
                else:
                    pos.append((col, j, _AXIS[ch[0]]))
                col += 1
        r = np.array(rot, dtype=np.intp).reshape(-1, 3).T
        p = np.array(pos, dtype=np.intp).reshape(-1, 3).T
        return r[0], r[1], r[2], p[0], p[1], p[2]

    def rotations_deg(self) -> np.ndarray:
        """(T, J, 3) Euler angles in degrees, in each joint's own channel order.

        Joints without rotation channels get zeros; a joint with fewer than 3 rotation
        channels fills the leading slots.
        """
        rc, rj, rs, _, _, _ = self._layout()
        out = np.zeros((self.num_frames, len(self.joints), 3))
        out[:, rj, rs] = self.motion[:, rc]
        return out

    def positions(self) -> np.ndarray:
        """(T, J, 3) local translations: position channels where present, else OFFSET."""
        _, _, _, pc, pj, pa = self._layout()
        out = np.repeat(self.offsets[None], self.num_frames, axis=0)
        out[:, pj, pa] = self.motion[:, pc]
        return out

    def with_motion(self, rotations_deg: np.ndarray, positions: np.ndarray) -> BvhData:
        """A copy with the same hierarchy and motion rebuilt from (T, J, 3) angles and positions.

        Only the position channels a joint has are written; the other entries of
        ``positions`` are ignored (so ``positions()`` output can be passed back unchanged).
        """
        rot = np.asarray(rotations_deg, dtype=np.float64)
        pos = np.asarray(positions, dtype=np.float64)
        num_joints = len(self.joints)
        if rot.ndim != 3 or rot.shape[1:] != (num_joints, 3) or pos.shape != rot.shape:
            raise ValueError(f"expected rotations and positions of shape (T, {num_joints}, 3), "
                             f"got {rot.shape} and {pos.shape}")
        rc, rj, rs, pc, pj, pa = self._layout()
        motion = np.zeros((rot.shape[0], self.motion.shape[1]))
        motion[:, rc] = rot[:, rj, rs]
        motion[:, pc] = pos[:, pj, pa]
        return BvhData([_copy_joint(j) for j in self.joints], self.frame_time, motion)


def _copy_joint(j: BvhJoint, parent: int | None = None) -> BvhJoint:
    return replace(j, parent=j.parent if parent is None else parent, offset=j.offset.copy(),
                   end_site=None if j.end_site is None else j.end_site.copy())


class _Tokens:
    """Whitespace-separated tokens of the header with their 1-based line numbers."""

    def __init__(self, lines: list[str], path: str) -> None:
        self.lines, self.path = lines, path
        self.row = 0  # index of the next line to split
        self.buf: list[str] = []
        self.pos = 0
        self.line = 1

    def peek(self) -> tuple[str, int] | None:
        while self.pos >= len(self.buf):
            if self.row >= len(self.lines):
                return None
            self.buf, self.pos = _TOKEN.findall(self.lines[self.row]), 0
            self.row += 1
            self.line = self.row
        return self.buf[self.pos], self.line

    def next(self, expected: str) -> tuple[str, int]:
        item = self.peek()
        if item is None:
            raise BvhError(self.path, len(self.lines), f"unexpected end of file: expected {expected}")
        self.pos += 1
        return item

    def error(self, line: int, message: str) -> BvhError:
        return BvhError(self.path, line, message)


def _finite(tok: str) -> float | None:
    try:
        v = float(tok)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _read_offset(tk: _Tokens, owner: str) -> np.ndarray:
    tok, line = tk.next(f"'OFFSET' in {owner}")
    if tok.upper() != "OFFSET":
        raise tk.error(line, f"expected 'OFFSET' in {owner}, found {tok!r}")
    items = [tk.next("'OFFSET' followed by 3 numbers") for _ in range(3)]
    values = [_finite(t) for t, _ in items]
    for (_, bad_line), v in zip(items, values):
        if v is None:
            found = " ".join([tok] + [t for t, _ in items])
            raise tk.error(bad_line, f"expected 'OFFSET' followed by 3 finite numbers, found {found!r}")
    return np.array(values, dtype=np.float64)


def _read_channels(tk: _Tokens, joint: str) -> tuple[str, ...]:
    _, line = tk.next("'CHANNELS'")
    tok, tok_line = tk.next("a channel count after 'CHANNELS'")
    if not (tok.isascii() and tok.isdigit()):
        raise tk.error(tok_line, f"expected 'CHANNELS' followed by a channel count, found 'CHANNELS {tok}'")
    count = int(tok)
    names: list[str] = []
    while len(names) < count:
        item = tk.peek()
        if item is None or item[0].upper() in _STRUCTURAL or _finite(item[0]) is not None:
            nxt = "end of file" if item is None else repr(item[0])
            raise tk.error(line, f"joint {joint!r}: 'CHANNELS {count}' but only {len(names)} "
                                 f"channel names follow (then {nxt})")
        name, name_line = tk.next("a channel name")
        canon = _CANONICAL.get(name.lower())
        if canon is None:
            raise tk.error(name_line, f"joint {joint!r}: unknown channel {name!r}, expected one of "
                                      f"{', '.join(CHANNEL_NAMES)}")
        if canon in names:
            raise tk.error(name_line, f"joint {joint!r}: channel {canon!r} listed twice")
        names.append(canon)
    item = tk.peek()
    if item is not None and item[0].lower() in _CANONICAL:
        raise tk.error(line, f"joint {joint!r}: 'CHANNELS {count}' but more channel names "
                             f"follow ({item[0]!r})")
    return tuple(names)


def _open_joint(tk: _Tokens, joints: list[BvhJoint], defined: dict[str, int], parent: int,
                keyword: str) -> tuple[int, int]:
    """Parse `name { OFFSET .. [CHANNELS ..]` after ROOT/JOINT; return (index, line of '{')."""
    name, line = tk.next(f"a joint name after {keyword!r}")
    if name in ("{", "}"):
        raise tk.error(line, f"expected a joint name after {keyword!r}, found {name!r}")
    if name in defined:
        raise tk.error(line, f"duplicate joint name {name!r} (first defined at line {defined[name]})")
    defined[name] = line
    brace, brace_line = tk.next(f"'{{' after joint {name!r}")
    if brace != "{":
        raise tk.error(brace_line, f"expected '{{' after joint {name!r}, found {brace!r}")
    offset = _read_offset(tk, f"joint {name!r}")
    item = tk.peek()
    # CHANNELS is optional so that exporters omitting it for 0-channel joints still load.
    channels = _read_channels(tk, name) if item and item[0].upper() == "CHANNELS" else ()
    joints.append(BvhJoint(name, parent, offset, channels))
    return len(joints) - 1, brace_line


def _parse_tree(tk: _Tokens, joints: list[BvhJoint], defined: dict[str, int]) -> None:
    """Parse one ROOT block (keyword already consumed), iteratively so depth is unbounded."""
    stack = [_open_joint(tk, joints, defined, -1, "ROOT")]
    while stack:
        j, brace_line = stack[-1]
        name = joints[j].name
        where = f"in joint {name!r} (its '{{' is at line {brace_line})"
        tok, line = tk.next(f"'JOINT', 'End Site' or '}}' {where}; unbalanced braces?")
        key = tok.upper()
        if key == "JOINT":
            stack.append(_open_joint(tk, joints, defined, j, "JOINT"))
        elif key in ("END", "ENDSITE"):
            if key == "END":
                site, site_line = tk.next("'Site' after 'End'")
                if site.upper() != "SITE":
                    raise tk.error(site_line, f"expected 'End Site', found 'End {site}'")
            if joints[j].end_site is not None:
                raise tk.error(line, f"joint {name!r} has a second End Site")
            b, b_line = tk.next("'{' after 'End Site'")
            if b != "{":
                raise tk.error(b_line, f"expected '{{' after 'End Site', found {b!r}")
            joints[j].end_site = _read_offset(tk, f"the End Site of joint {name!r}")
            b, b_line = tk.next(f"'}}' closing the End Site of joint {name!r}")
            if b != "}":
                raise tk.error(b_line, f"expected '}}' closing the End Site of joint {name!r}, found {b!r}")
        elif tok == "}":
            stack.pop()
        elif key in ("ROOT", "MOTION"):
            raise tk.error(line, f"unbalanced braces: expected '}}' to close joint {name!r} "
                                 f"(opened at line {brace_line}), found {tok!r}")
        else:
            raise tk.error(line, f"expected 'JOINT', 'End Site' or '}}' {where}, found {tok!r}")


def _labelled(tk: _Tokens, label: str) -> tuple[str, int, str]:
    """Consume a label such as 'Frame Time:' however it is spaced; return (value, line, text)."""
    target, acc, seen = label.replace(" ", "").upper(), "", []
    line = tk.line
    while len(acc) < len(target):
        tok, line = tk.next(f"'{label}'")
        seen.append(tok)
        acc += tok
        if not target.startswith(acc.upper()[:len(target)]):
            raise tk.error(line, f"expected '{label}', found {' '.join(seen)!r}")
    if len(acc) > len(target):  # value glued to the label, e.g. 'Frames:10'
        return acc[len(target):], line, " ".join(seen)
    tok, line = tk.next(f"a value after '{label}'")
    return tok, line, " ".join(seen + [tok])


def parse_bvh(text: str, path: str = "<string>") -> BvhData:
    """Parse BVH text; ``path`` is only used in error messages."""
    path = str(os.fspath(path))
    text = text.removeprefix("\ufeff")
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if not text.strip():
        raise BvhError(path, 1, "empty file: expected 'HIERARCHY'")
    tk = _Tokens(lines, path)
    tok, line = tk.next("'HIERARCHY'")
    if tok.upper() != "HIERARCHY":
        raise tk.error(line, f"expected 'HIERARCHY', found {tok!r}")
    joints: list[BvhJoint] = []
    defined: dict[str, int] = {}
    while True:
        tok, line = tk.next("'MOTION' (or another 'ROOT')" if joints else "'ROOT'")
        if tok.upper() == "ROOT":
            _parse_tree(tk, joints, defined)
        elif tok.upper() == "MOTION":
            break
        elif tok == "}":
            raise tk.error(line, "unbalanced braces: '}' without a matching '{'")
        else:
            raise tk.error(line, f"expected {'ROOT or MOTION' if joints else 'ROOT'}, found {tok!r}")
    if not joints:
        raise tk.error(line, "no joints: expected at least one 'ROOT' before 'MOTION'")

    value, frames_line, seen = _labelled(tk, "Frames:")
    if not (value.isascii() and value.isdigit()):
        raise tk.error(frames_line, f"expected 'Frames:' followed by a non-negative integer, found {seen!r}")
    num_frames = int(value)
    value, ft_line, seen = _labelled(tk, "Frame Time:")
    frame_time = _finite(value)
    if frame_time is None or frame_time <= 0:
        raise tk.error(ft_line, f"expected 'Frame Time:' followed by a positive number, found {seen!r}")
    if tk.pos < len(tk.buf):
        raise tk.error(ft_line, f"expected a line break after the frame time, found {tk.buf[tk.pos]!r}")
    motion = _parse_motion(lines, tk.row, num_frames, sum(len(j.channels) for j in joints),
                           path, frames_line)
    return BvhData(joints, frame_time, motion)


def _parse_motion(lines: list[str], start: int, num_frames: int, num_channels: int, path: str,
                  frames_line: int) -> np.ndarray:
    """Parse the frame lines ``lines[start:]``; blank lines are skipped."""
    body = lines[start:]
    counts = [len(s.split()) for s in body]
    rows = [i for i, n in enumerate(counts) if n]
    for k, i in enumerate(rows):
        if counts[i] != num_channels:
            hint = " (file truncated?)" if k == len(rows) - 1 and counts[i] < num_channels else ""
            raise BvhError(path, start + i + 1, f"expected {num_channels} values per frame, "
                                                f"found {counts[i]}{hint}")
    if num_channels == 0:
        # Frames of zero channels are blank lines, so their count cannot be checked.
        return np.zeros((num_frames, 0))
    if len(rows) < num_frames:
        missing_line = start + (rows[-1] + 2 if rows else 1)
        raise BvhError(path, missing_line, f"truncated: expected {num_frames} frames, found "
                                           f"{len(rows)} (Frames: at line {frames_line})")
    if len(rows) > num_frames:
        raise BvhError(path, start + rows[num_frames] + 1,
                       f"expected {num_frames} frames (Frames: at line {frames_line}), found "
                       f"{len(rows)}; extra frame lines start here")
    if num_frames == 0:
        return np.zeros((0, num_channels))
    data_lines = [body[i] for i in rows]
    try:
        # loadtxt's C parser is ~5x faster than float() per value on large files.
        motion = np.loadtxt(data_lines, dtype=np.float64, comments=None, ndmin=2)
    except ValueError as exc:
        for k, s in enumerate(data_lines):
            for c, tok in enumerate(s.split()):
                try:
                    float(tok)
                except ValueError:
                    raise BvhError(path, start + rows[k] + 1, f"expected a number, found {tok!r} "
                                   f"(frame {k}, column {c + 1})") from None
        raise BvhError(path, start + 1, f"could not parse motion data: {exc}") from None
    bad = ~np.isfinite(motion)
    if bad.any():
        k, c = (int(v) for v in np.argwhere(bad)[0])
        tok = data_lines[k].split()[c]
        raise BvhError(path, start + rows[k] + 1, f"expected a finite number, found {tok!r} "
                                                  f"(frame {k}, column {c + 1})")
    return motion


def read_bvh(path: str | os.PathLike) -> BvhData:
    """Read a UTF-8 BVH file (a BOM and CRLF line ends are fine)."""
    name = str(os.fspath(path))
    with open(path, "rb") as f:
        raw = f.read()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise BvhError(name, raw.count(b"\n", 0, exc.start) + 1, f"not valid UTF-8: {exc.reason}") from None
    return parse_bvh(text, name)


def _format_rows(values: np.ndarray, precision: int) -> list[str]:
    """Format a (T, C) array, one string per row.

    Each value gets `precision` decimals when |x| >= 1 (like '%.6f', minus trailing
    zeros) and `precision` significant digits below 1, so tiny angles such as 5e-7
    keep their relative accuracy instead of rounding to 0.
    """
    rows, cols = values.shape
    if cols == 0:
        return [""] * rows
    with np.errstate(divide="ignore"):
        digits = np.floor(np.log10(np.abs(values))) + 1  # -inf for zeros
    sig = np.clip(precision + np.clip(digits, 0, None), 1, 17).astype(np.int64)
    fmt = " ".join(["%.*g"] * cols)
    out = []
    pair: list[object] = [0] * (2 * cols)
    for s, v in zip(sig.tolist(), values.tolist()):
        pair[0::2], pair[1::2] = s, v
        out.append(fmt % tuple(pair))
    return out


def format_bvh(data: BvhData, precision: int = 6) -> str:
    """BVH text of ``data``, tab-indented; numbers use `precision` decimals (see _format_rows)."""
    if precision < 0:
        raise ValueError(f"precision must be >= 0, got {precision}")
    if not np.isfinite(data.motion).all():
        raise ValueError("motion contains NaN or inf, which BVH readers reject")
    offsets = _format_rows(data.offsets, precision)
    out = ["HIERARCHY"]
    open_joints: list[int] = []

    def close() -> None:
        joint = data.joints[open_joints.pop()]
        ind = "\t" * len(open_joints)
        if joint.end_site is not None:
            site = _format_rows(joint.end_site[None], precision)[0]
            out.extend([f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {site}", f"{ind}\t}}"])
        out.append(f"{ind}}}")

    # BvhData guarantees depth-first order, so closing blocks until the parent is on top
    # reproduces the hierarchy and keeps the motion columns in file order.
    for i, joint in enumerate(data.joints):
        while open_joints and open_joints[-1] != joint.parent:
            close()
        ind = "\t" * len(open_joints)
        out.extend([f"{ind}{'ROOT' if joint.parent < 0 else 'JOINT'} {joint.name}", f"{ind}{{",
                    f"{ind}\tOFFSET {offsets[i]}",
                    f"{ind}\tCHANNELS {len(joint.channels)} {' '.join(joint.channels)}".rstrip()])
        open_joints.append(i)
    while open_joints:
        close()
    # '%.7f' is the customary look; fall back to repr where it would lose accuracy (1/24 s).
    frame_time = f"{data.frame_time:.7f}"
    if float(frame_time) != data.frame_time:
        frame_time = repr(data.frame_time)
    out.extend(["MOTION", f"Frames:\t{data.num_frames}", f"Frame Time:\t{frame_time}"])
    out.extend(_format_rows(data.motion, precision))
    return "\n".join(out) + "\n"


def write_bvh(path: str | os.PathLike, data: BvhData, precision: int = 6) -> None:
    text = format_bvh(data, precision)
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)


def add_joint(data: BvhData, name: str, parent: int, offset: object,
              channels: tuple[str, ...] = ("Zrotation", "Xrotation", "Yrotation"),
              end_site: object = None) -> BvhData:
    """A copy of ``data`` with a new joint placed right after ``parent``'s subtree.

    ``parent=-1`` appends a new root. The new joint's rotation columns are zero and its
    position columns (if any) hold its offset, so under the replace convention it stays
    at its offset instead of collapsing onto the parent. Other columns are unchanged.
    """
    num_joints = len(data.joints)
    if not -1 <= parent < num_joints:
        raise ValueError(f"parent {parent} out of range for {num_joints} joints")
    if name in data.names:
        raise ValueError(f"joint {name!r} already exists")
    new = BvhJoint(name, parent, offset, tuple(channels), end_site)
    at = num_joints
    if parent >= 0:
        # Depth-first order keeps a subtree contiguous right after its root.
        subtree, at = {parent}, parent + 1
        while at < num_joints and data.joints[at].parent in subtree:
            subtree.add(at)
            at += 1
    joints = [_copy_joint(j, j.parent + 1 if j.parent >= at else j.parent) for j in data.joints]
    joints.insert(at, new)
    col = sum(len(j.channels) for j in data.joints[:at])
    cols = np.zeros((data.num_frames, len(new.channels)))
    for k, ch in enumerate(new.channels):
        if ch.endswith("position"):
            cols[:, k] = new.offset[_AXIS[ch[0]]]
    motion = np.concatenate([data.motion[:, :col], cols, data.motion[:, col:]], axis=1)
    return BvhData(joints, data.frame_time, motion)
