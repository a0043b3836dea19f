"""The options of one session or request: every default and bound, written once.

:class:`SessionOptions` is what the engine runs with. The service's websocket
``open`` message and REST request models, the Python client's defaults and the
``handprior complete`` flags are all derived from its fields (their defaults, and
their descriptions from :func:`describe`), so a default changed here changes
everywhere. Torch-free and pydantic-free, so the client can import it.

Bounds live in each field's metadata; :meth:`SessionOptions.validate` is the one
check, raising ``SessionError('bad_options')`` naming the option and its range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from numbers import Integral, Real
from typing import Any, Literal, get_args, get_type_hints

from handprior_runtime.core.constants import DIFFUSION_STEPS, MODEL_FPS, WINDOW_FRAMES
from handprior_runtime.engine.errors import SessionError

Sampler = Literal["auto", "distilled", "ddim", "ddpm"]
SAMPLERS: tuple[str, ...] = get_args(Sampler)

# Whole clips (``handprior complete``, REST /v1/complete) commit whole windows:
# the paper's non-overlapping L-frame windows, and the fewest windows per clip.
BATCH_COMMIT = WINDOW_FRAMES

SEED_LIMIT = 2**63  # seeds are 63-bit: they hash into a torch generator seed and travel as msgpack int64


def _option(default: Any, doc: str, lo: float | None = None, hi: float | None = None) -> Any:
    return field(default=default, metadata={"doc": doc, "lo": lo, "hi": hi})


@dataclass(frozen=True)
class SessionOptions:
    """How one stream (or one whole-clip request) is completed. Call :meth:`validate`."""

    commit: int = _option(15, "frames emitted per window; lower: less latency, "
                              f"{WINDOW_FRAMES}: the paper's whole windows", 1, WINDOW_FRAMES)
    steps: int = _option(8, "steps of the prior's sampler ('ddim', 'ddpm'; each two denoiser passes, one at "
                            "guidance 1); "
                            "8 is chosen by measurement (README, quality against speed); the distilled "
                            "student has its own", 1, DIFFUSION_STEPS)
    sampler: Sampler = _option("auto", "'distilled' (the few-step student of the prior: one pass per step, "
                                       "guidance an input), 'ddim' (the prior, respaced), 'ddpm' (the prior, "
                                       "ancestral: the paper's), or 'auto': 'distilled' where the model has a "
                                       "student and the window has no controls and a guidance it was trained "
                                       "for, else 'ddim'")
    # 1 by measurement (README, "How much guidance"; 40 test clips x 3 seeds): against 1.5, the
    # student's wrist 13.5 deg from the capture instead of 17.3, MPJPE 3.53 cm instead of 4.19,
    # jerk 0.825 instead of 0.858 at the same FID (0.226 / 0.220), diversity 0.43 instead of
    # 0.54. Guidance pushes the sample away from the unconditional branch, the wrist too far.
    guidance: float = _option(1.0, "classifier-free guidance scale s (paper eq. 9); 1: the conditional "
                                   "branch alone (chosen by measurement: README, how much guidance), "
                                   "above 1: more varied hands further from the body's, 0: the "
                                   "unconditional branch", 0.0, 20.0)
    history_weight: float = _option(1.0, "how firmly a window keeps to the hands before it: each denoising step "
                                         "mixes the prediction given the P-frame history (h) with the one given "
                                         "none (c, the cold start the prior is trained for) as c + w (h - c); "
                                         "1: the paper's (history alone), below 1: hands that leave a held pose "
                                         "more readily, at twice the denoiser rows (README, \"Hands that hold one "
                                         "pose\")", 0.0, 2.0)
    eta: float = _option(0.0, "DDIM stochasticity; 0: deterministic given the seed's initial noise, "
                              "1: as random as DDPM (unused by 'ddpm' and 'distilled')", 0.0, 1.0)
    seed: int = _option(0, "seeds the session's noise: same seed and input, same hands", 0, SEED_LIMIT - 1)
    fps: float = _option(MODEL_FPS, f"the input's frame rate; other rates than {MODEL_FPS:g} are resampled "
                                    "in and out", 1.0, 240.0)
    blend: int = _option(8, "frames over which a window's start eases in from the motion before it "
                            "(0: off)", 0, WINDOW_FRAMES)
    max_pending: int = _option(900, "frames accepted but not yet answered before further frames are "
                                    "refused with 'backpressure'", WINDOW_FRAMES)

    def validate(self, max_steps: int = DIFFUSION_STEPS) -> None:
        """Raise ``SessionError('bad_options')`` naming the first option out of range.
        ``max_steps`` lowers the cap on ``steps`` (the service's ``Settings.max_steps``);
        no cap goes past the trained schedule's DIFFUSION_STEPS."""
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = bounds(f.name, max_steps)
            kind = _TYPES[f.name]
            if kind is Sampler:
                if value not in SAMPLERS:
                    raise _bad(f"{f.name} must be one of {', '.join(map(repr, SAMPLERS))}, got {value!r}")
                continue
            if kind is int:
                ok = isinstance(value, Integral) and not isinstance(value, bool)
                what = "an integer"
            else:
                ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)
                what = "a number"
            if ok:
                ok = (lo is None or value >= lo) and (hi is None or value <= hi)
            if not ok:
                raise _bad(f"{f.name} must be {what} {range_text(lo, hi)}, got {value!r}")


def _bad(message: str) -> SessionError:
    return SessionError("bad_options", message)


_TYPES = get_type_hints(SessionOptions)
_FIELDS = {f.name: f for f in fields(SessionOptions)}
OPTION_NAMES: tuple[str, ...] = tuple(_FIELDS)
DEFAULTS = SessionOptions()


def bounds(name: str, max_steps: int | None = None) -> tuple[float | None, float | None]:
    """(lowest, highest) allowed value of option ``name`` (None: unbounded)."""
    meta = _FIELDS[name].metadata
    hi = meta["hi"]
    if name == "steps" and max_steps is not None:
        hi = min(hi, max_steps)
    return meta["lo"], hi


def range_text(lo: float | None, hi: float | None) -> str:
    """'in [lo, hi]', '>= lo', '<= hi' or '' (unbounded)."""
    if lo is not None and hi is not None:
        return f"in [{_num(lo)}, {_num(hi)}]"
    return f">= {_num(lo)}" if lo is not None else f"<= {_num(hi)}" if hi is not None else ""


def _num(v: float) -> str:
    return str(v) if isinstance(v, int) else f"{v:g}"


def describe(name: str, max_steps: int | None = None) -> str:
    """The documentation of option ``name`` with its range (for schemas and --help)."""
    lo, hi = bounds(name, max_steps)
    doc = _FIELDS[name].metadata["doc"]
    rng = range_text(lo, hi)
    return f"{doc} ({rng})" if rng else doc


def default(name: str) -> Any:
    return _FIELDS[name].default


def type_of(name: str) -> Any:
    """The annotation of option ``name`` (int, float or the Sampler literal)."""
    return _TYPES[name]


def option_schema(names: tuple[str, ...] = OPTION_NAMES, max_steps: int | None = None,
                  commit: int | None = None) -> dict[str, dict]:
    """name -> {"default", "lo", "hi", "doc"} (the sampler also its "choices"), for
    clients that cannot import this module: the viewer (``GET /v1/options``) and the
    Blender add-on. ``commit``: another default for it (whole clips: BATCH_COMMIT)."""
    out: dict[str, dict] = {}
    for name in names:
        lo, hi = bounds(name, max_steps)
        value = commit if name == "commit" and commit is not None else default(name)
        out[name] = {"default": value, "lo": lo, "hi": hi, "doc": _FIELDS[name].metadata["doc"]}
    if "sampler" in out:
        out["sampler"]["choices"] = list(SAMPLERS)
    return out


# The options the Blender add-on offers. The add-on runs in Blender's own Python,
# which has no handprior, so it reads them from a JSON file generated from the
# fields above (``python -m handprior_runtime.engine.options``); a test checks
# that the file it ships matches this module.
ADDON_OPTIONS: tuple[str, ...] = ("steps", "guidance", "seed", "sampler", "commit")


def addon_schema() -> dict[str, dict]:
    """The add-on's options: whole clips, so commit defaults to BATCH_COMMIT; and its
    controls' guidance (engine/controls.py), whose default depends on the control kind."""
    from handprior_runtime.engine.controls import CONTROL_GUIDANCE_RANGE, DEFAULT_CONTROL_GUIDANCE

    out = option_schema(ADDON_OPTIONS, commit=BATCH_COMMIT)
    lo, hi = CONTROL_GUIDANCE_RANGE
    out["control_guidance"] = {"default": dict(DEFAULT_CONTROL_GUIDANCE), "lo": lo, "hi": hi,
                               "doc": "guidance scale of the controls, separate from the body guidance; "
                                      "by default each kind's (a prompt takes 'text')"}
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(addon_schema(), indent=1))
