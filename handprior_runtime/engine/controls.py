"""What a session's controls are (paper 3.5-3.6): the request, its resolved form, the ack.

A session's controls are per-session adapter state: attribute levels (``{"fist":
0.8, "spread_left": 0.2}``), a text prompt, or both, with their own control
guidance scale; or none (the prior alone). They are set when the session opens
or any time later, and apply from the session's next window on (a window in
flight keeps the controls it was submitted with).

- :class:`ControlRequest`: what a client asks for, from every entry point (the
  websocket's ``open`` and ``set_controls``, REST ``/v1/complete``, ``handprior
  complete``). Torch-free, so the Python client and the CLI can build one.
- :class:`SessionControls`: a request validated against the loaded adapters and
  turned into one control vector per adapter kind (the text embedded once per
  distinct prompt); built by :class:`~handprior_runtime.engine.control_adapters.EngineControls`.
- :class:`ControlsAck`: the window index (and first input frame) from which new
  controls apply.

Every refusal is a ``SessionError``: ``bad_control`` (unknown attribute, level
outside [0, 1], empty or too long prompt, guidance out of range) or
``control_unavailable`` (no adapter of that kind for this prior, text without the
``text`` extra, a backend that cannot run adapters). A refused request changes
nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from numbers import Real
from typing import Any, Iterable, Mapping

import numpy as np

from handprior_runtime.engine.errors import SessionError

# Control guidance s_control of x = x_u + s_body (x_body - x_u) + s_control (x_control - x_body),
# within the same bounds as the body guidance. Its default differs per kind, by
# measurement (README "Control"): attributes 2 (the requested fist levels are
# tracked best at 2, not at 1 or 1.5); text 1.5, where the prompts' hands stay as
# near the data's hands of their kind as the prior's are (at 2 the clenched
# prompt's are 1.3 times as far, the wave prompt's twice on bodies that wave).
# A request with a prompt takes the text default: its realism is what binds.
DEFAULT_CONTROL_GUIDANCE: dict[str, float] = {"attribute": 2.0, "text": 1.5}
# The first window that new controls apply to weighs its history at most this
# (SessionOptions.history_weight): a history of hands made without them can
# outweigh the adapter. Measured on the bundled prior, a bowing body whose open
# hands were the history kept them open under fist 1 (raw fist 0.006, the
# uncontrolled stream's 0.003) where the same request from the stream's start
# gave 0.38; at 0.5 the hands close within the window.
CONTROL_SWITCH_HISTORY_WEIGHT = 0.5
CONTROL_GUIDANCE_RANGE = (0.0, 20.0)
MAX_ATTRIBUTE_KEYS = 16  # more keys than any adapter's attributes x sides: a malformed request


def unchanged(exc: SessionError) -> SessionError:
    """A refusal of new controls for a running session, saying that its controls stay as they were."""
    return SessionError(exc.code, f"{exc.message}; the session's controls are unchanged")


def bad_control(message: str) -> SessionError:
    return SessionError("bad_control", message)


def control_unavailable(message: str) -> SessionError:
    return SessionError("control_unavailable", message)


@dataclass(frozen=True)
class ControlRequest:
    """A client's controls. Nothing given (no attributes, no text) means no control."""

    attributes: Mapping[str, float] | None = None  # attribute (or attribute_left / _right) -> level in [0, 1]
    text: str | None = None  # a prompt naming the hands' behaviour
    guidance: float | None = None  # control guidance scale; None: the default of its kind (default_guidance)

    @property
    def empty(self) -> bool:
        return not self.attributes and self.text is None

    @property
    def default_guidance(self) -> float:
        """The control guidance a request without one runs at: the text default where it has
        a prompt, else the attribute default (DEFAULT_CONTROL_GUIDANCE)."""
        return DEFAULT_CONTROL_GUIDANCE["text" if self.text is not None else "attribute"]

    def checked_guidance(self) -> float:
        """The control guidance scale, or ``bad_control`` naming its range."""
        g = self.default_guidance if self.guidance is None else self.guidance
        lo, hi = CONTROL_GUIDANCE_RANGE
        if isinstance(g, bool) or not isinstance(g, Real) or not math.isfinite(g) or not lo <= g <= hi:
            raise bad_control(f"control guidance must be a number in [{lo:g}, {hi:g}], got {g!r}")
        return float(g)

    @classmethod
    def from_fields(cls, attributes: Any = None, text: Any = None, guidance: Any = None) -> "ControlRequest":
        """A request from untrusted message fields: the shapes checked here, the names and
        values against the adapters when it is resolved."""
        if attributes is not None:
            if not isinstance(attributes, Mapping):
                raise bad_control(f"attributes must be a map of attribute name -> level, got {type(attributes).__name__}")
            if len(attributes) > MAX_ATTRIBUTE_KEYS:
                raise bad_control(f"attributes names {len(attributes)} keys; at most {MAX_ATTRIBUTE_KEYS}")
            attributes = dict(attributes)
        if text is not None and not isinstance(text, str):
            raise bad_control(f"text must be a string, got {type(text).__name__}")
        return cls(attributes or None, text, guidance)


def parse_attribute_flags(flags: Iterable[str]) -> dict[str, float]:
    """``["fist=0.8", "spread=0.2"]`` (the CLI's repeated ``--attribute`` and REST's
    ``?attribute=``) -> ``{"fist": 0.8, "spread": 0.2}``; a malformed one is ``bad_control``."""
    out: dict[str, float] = {}
    for flag in flags:
        name, sep, value = str(flag).partition("=")
        name = name.strip()
        if not sep or not name:
            raise bad_control(f"an attribute is NAME=LEVEL (e.g. fist=0.8), got {flag!r}")
        try:
            out[name] = float(value)
        except ValueError:
            raise bad_control(f"attribute {name!r}: the level must be a number in [0, 1], got {value.strip()!r}") from None
    return out


@dataclass(frozen=True)
class SessionControls:
    """A validated control state: one control vector per adapter kind that takes part."""

    attributes: dict[str, float]  # as requested (validated); {} without attribute control
    text: str | None  # the prompt, whitespace normalised; None without text control
    guidance: float  # control guidance scale
    vectors: dict[str, np.ndarray] = field(repr=False)  # adapter kind -> (control_dim,) float32

    def describe(self) -> dict:
        """The controls as replies and reports show them."""
        return {"attributes": dict(self.attributes) or None, "text": self.text, "guidance": self.guidance}


@dataclass(frozen=True)
class ControlsAck:
    """Where new controls take effect: the session's window ``window`` and every one after
    it; ``first_frame`` is the first input frame at or after that window's first model
    frame (its hands ease in over the session's ``blend`` frames)."""

    window: int
    first_frame: int
    controls: SessionControls | None

    def to_message(self, session: str) -> dict:
        return {"type": "controls_set", "session": session, "window": self.window, "first_frame": self.first_frame,
                "controls": None if self.controls is None else self.controls.describe()}
