"""The distilled student an engine serves beside its prior (sampler ``distilled``).

:func:`load_student` mirrors the control adapters' loading:

- ``student=None`` (the default): the bundled student
  (``handprior_runtime/assets/default_student``) when it was distilled from this
  prior. On the bundled prior, a stale bundled student (distilled from an earlier
  prior) is refused with the command that re-distils it; on any other prior it
  simply does not apply, and ``auto`` runs the prior's own sampler.
- ``student="DIR"``: exactly that one; it must name this prior as its teacher.
- ``student="none"``: none.

A student shares its teacher's condition encoder (frozen in distillation,
model/distillation.py), which is checked here bit for bit: the engine encodes a
window once, with the prior, and either runs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from handprior_runtime.engine.control_adapters import bundled_prior_sha
from handprior_runtime.model.checkpoint import CheckpointError, LoadedModel, load_checkpoint
from handprior_runtime.model.diffusion import CosineSchedule
from handprior_runtime.engine.samplers import schedule_over
from handprior_runtime.model.distillation import META_KEY, distillation_record, encoders_match

BUNDLED_STUDENT = Path(__file__).parents[1] / "assets" / "default_student"
NO_STUDENT = "none"
# The recipe of the bundled student (README "The distilled sampler"): two
# progressive stages, 8 guided DDIM steps -> 4 single passes -> 2, the 2-pass
# student against the prior itself with the derivative terms, then 2 -> 1 pass.
REDISTIL_COMMAND = (
    "handprior train student --teacher handprior_runtime/assets/default_model --data DATA --steps 4 "
    "--train-steps 2000 --out runs/student-4 --overwrite && "
    "handprior train student --teacher runs/student-4/student --data DATA --steps 2 --train-steps 1500 "
    "--out runs/student-2 --overwrite && "
    "handprior train student --teacher handprior_runtime/assets/default_model --init runs/student-2/student "
    "--data DATA --steps 2 --derivative-weight 1.0 --lr 0.0001 --train-steps 600 --out runs/student-2s --overwrite && "
    "handprior train student --teacher runs/student-2s/student --data DATA --steps 1 --derivative-weight 1.0 "
    "--train-steps 1500 --out runs/student-1 --overwrite && "
    "cp runs/student-1/student/* handprior_runtime/assets/default_student/"
)


# The student's prediction is low-passed over the window's frames with this
# binomial filter (gain 1 for still hands, 0 at 15 Hz, 0.5 at 7.5 Hz at 30 FPS).
# Measured (README, "The distilled sampler"; 40 test clips x 3 seeds): the
# distilled x0 carries a residual error that is white over frames, which third
# differences amplify: jerk 1.15 against the prior's 0.95 (the capture's 0.82).
# Filtered, jerk is 0.85 while FID (0.342 vs 0.341), MPJPE (4.45 vs 4.45 cm),
# Root Error and diversity are unchanged: the filter removes that error, not the
# hands' motion. Five taps (1 4 6 4 1) gave 0.82, three are enough.
FRAME_FILTER = (0.25, 0.5, 0.25)


def smooth_over_frames(x0: torch.Tensor, taps: tuple[float, ...] = FRAME_FILTER) -> torch.Tensor:
    """``x0`` (B, L, D) filtered along L with ``taps`` (odd, summing to 1); the
    window's first and last frames are repeated beyond its ends."""
    r = len(taps) // 2
    if r == 0:
        return x0
    L = x0.shape[1]
    padded = torch.cat([x0[:, :1].expand(-1, r, -1), x0, x0[:, -1:].expand(-1, r, -1)], dim=1)
    out = taps[0] * padded[:, :L]
    for i in range(1, len(taps)):
        out = out + taps[i] * padded[:, i : i + L]
    return out


class StudentMismatch(CheckpointError):
    """A student distilled from another prior than the one it is served with."""


@dataclass
class Student:
    """A loaded student: its model, its sampler's entries and the guidance it was trained for."""

    loaded: LoadedModel
    timesteps: list[int]
    guidance_range: tuple[float, float]
    source: str

    @property
    def steps(self) -> int:
        return len(self.timesteps)

    @property
    def schedule(self) -> CosineSchedule:
        return schedule_over(self.timesteps)

    def fits(self, guidance: float) -> bool:
        lo, hi = self.guidance_range
        return lo <= guidance <= hi

    def describe(self) -> dict:
        d = self.loaded.meta[META_KEY]
        return {"steps": self.steps, "timesteps": self.timesteps, "guidance_range": list(self.guidance_range),
                "teacher": d["teacher"], "checksum": self.loaded.meta["checksum"], "source": self.source,
                "validation": d.get("validation"), "frame_filter": list(FRAME_FILTER)}


def _read(directory: Path, teacher: LoadedModel, device) -> Student:
    loaded = load_checkpoint(directory, device)
    try:
        rec = distillation_record(loaded, directory)
    except ValueError as e:
        raise CheckpointError(str(e)) from None
    teacher_sha = rec.teacher
    if teacher_sha != teacher.meta["checksum"]:
        raise StudentMismatch(f"{directory}: distilled from the prior {teacher_sha[:12]}, not from the served "
                              f"prior {teacher.meta['checksum'][:12]}")
    if loaded.config.replace(guidance_input=False) != teacher.config:
        raise StudentMismatch(f"{directory}: its architecture differs from the served prior's")
    if not encoders_match(loaded.model, teacher.model):
        raise StudentMismatch(f"{directory}: its condition encoder differs from the served prior's")
    return Student(loaded, rec.timesteps, rec.guidance_range, str(directory))


def load_student(teacher: LoadedModel, student: str | None = None, device: str | torch.device = "cpu") -> Student | None:
    """The student to serve beside ``teacher`` (module docstring), or None."""
    if student == NO_STUDENT:
        return None
    if student is not None:
        return _read(Path(student), teacher, device)
    if not (BUNDLED_STUDENT / "config.json").is_file():
        return None
    try:
        return _read(BUNDLED_STUDENT, teacher, device)
    except StudentMismatch as e:
        if teacher.meta["checksum"] == bundled_prior_sha():
            raise StudentMismatch(f"the bundled student is stale ({e}); re-distil it: {REDISTIL_COMMAND}") from None
        return None
