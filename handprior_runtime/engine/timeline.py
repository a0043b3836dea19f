"""A stream's bookkeeping: where it stands on its two clocks, and its frame buffers.

A session receives input frames at the stream's own rate, makes model frames at
the model's 30 FPS from them (interpolated between the input frames around
each), generates hands for those, and answers every input frame with hands
interpolated back to its time. :class:`Timeline` holds the four counters that
say how far each step has come and the arithmetic that relates them;
:class:`FrameRows` holds per-frame arrays by stream frame number and drops the
rows no later step reads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handprior_runtime.core.constants import MODEL_FPS

_SNAP = 1e-9  # as in core.interpolation: a position this close below a whole frame is that frame


@dataclass
class Timeline:
    """Counters of one stream. Always answered <= received (input frames) and
    done <= made (model frames); the hands of input frame i are interpolated
    from model frames floor(u) and floor(u) + 1, u = i * 30 / fps."""

    fps: float  # the stream's frame rate
    received: int = 0  # input frames accepted
    answered: int = 0  # input frames whose hands went out
    made: int = 0  # model frames made from the input (template pose and body features)
    done: int = 0  # model frames with generated hands

    @property
    def pending(self) -> int:
        """Input frames accepted and not yet answered."""
        return self.received - self.answered

    @property
    def waiting(self) -> int:
        """Model frames made that have no hands yet."""
        return self.made - self.done

    def model_time(self, frames: np.ndarray | int) -> np.ndarray:
        """Input frame numbers -> positions on the model's frame axis."""
        return np.asarray(frames, dtype=np.float64) * (MODEL_FPS / self.fps)

    def input_time(self, frames: np.ndarray | int) -> np.ndarray:
        """Model frame numbers -> positions on the input's frame axis."""
        return np.asarray(frames, dtype=np.float64) * (self.fps / MODEL_FPS)

    def makeable(self) -> int:
        """Model frames the input so far allows: frame k sits at input position
        k * fps / 30 between two input frames, so every one at or before the newest
        input frame can be made."""
        if self.received == 0:
            return 0
        return int(np.floor(self.model_time(self.received - 1) + _SNAP)) + 1

    def answerable(self, final: bool = False) -> int:
        """Input frames [0, n) whose hands can be sent: those at or before the last
        model frame with hands; with ``final`` (a flush has generated everything)
        all of them, the last hands held."""
        if final:
            return self.received
        if self.done == 0:
            return 0
        return min(self.received, int(np.floor(self.input_time(self.done - 1) + _SNAP)) + 1)

    def oldest_model_frame_needed(self) -> int:
        """The first model frame later answers (or windows) may still read."""
        return min(int(np.floor(self.model_time(self.answered))) - 1, self.done)

    def oldest_input_frame_needed(self) -> int:
        """The first input frame later model frames or answers may still read (the
        one before the next unanswered frame, for interpolation)."""
        return max(self.answered - 1, 0)


class FrameRows:
    """Per-frame arrays that share one frame numbering: row 0 of each is frame
    ``base``. Arrays may hold different numbers of rows (some steps run ahead of
    others). Rows live in buffers that grow by doubling, so an append copies only
    the new rows (a stream appends one frame at a time: copying the whole array
    each time cost a megabyte of allocation per frame and session); the oldest rows
    are dropped in chunks. The arrays handed out are views: read them before the
    next :meth:`drop_before`, which moves rows within the buffers."""

    def __init__(self, **empty: np.ndarray) -> None:
        self.base = 0
        self._buffers = dict(empty)
        self._rows = {name: len(a) for name, a in empty.items()}

    def append(self, **rows: np.ndarray) -> None:
        for name, new in rows.items():
            n, buf = self._rows[name], self._buffers[name]
            need = n + len(new)
            if need > len(buf):
                grown = np.empty((max(need, 2 * len(buf), 16),) + buf.shape[1:], dtype=buf.dtype)
                grown[:n] = buf[:n]
                self._buffers[name] = buf = grown
            buf[n:need] = new
            self._rows[name] = need

    def __getitem__(self, name: str) -> np.ndarray:
        """All kept rows of ``name`` (row 0 is frame ``base``)."""
        return self._buffers[name][: self._rows[name]]

    def at(self, name: str, frames: np.ndarray) -> np.ndarray:
        """The rows of frames ``frames`` (stream frame numbers)."""
        return self[name][np.asarray(frames) - self.base]

    def span(self, name: str, start: int, stop: int) -> np.ndarray:
        return self[name][start - self.base : stop - self.base]

    def clear(self) -> None:
        """Forget every row and free the buffers (the frame numbering stays)."""
        self._buffers = {k: v[:0].copy() for k, v in self._buffers.items()}
        self._rows = dict.fromkeys(self._rows, 0)

    def drop_before(self, frame: int, chunk: int = 256) -> None:
        """Forget the rows before ``frame``, once more than ``chunk`` of them piled up."""
        cut = frame - self.base
        if cut > chunk:
            for name, buf in self._buffers.items():
                keep = max(self._rows[name] - cut, 0)
                buf[:keep] = buf[cut : cut + keep].copy()
                self._rows[name] = keep
            self.base = frame
