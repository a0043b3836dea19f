"""The knobs of one evaluation (:class:`EvalSettings`) and the methods it can
compare the model with. Torch-free: ``handprior eval``'s flags are built from
these fields (their defaults and help) without loading a model.

The sampler knobs (commit, steps, sampler, guidance, history weight) take their defaults and
descriptions from :mod:`handprior_runtime.engine.options`, so the evaluation
measures what a session runs by default.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields, replace

from handprior_runtime.engine import options
from handprior_runtime.engine.controls import DEFAULT_CONTROL_GUIDANCE, ControlRequest
from handprior_runtime.engine.options import Sampler, SessionOptions

# The baselines of baselines.py, in table order.
BASELINES: tuple[str, ...] = ("rest", "mean", "nn", "regressor")
# The prior's ablations (ablations.py), trained with train_prior: name -> (table
# label, PriorConfig overrides). "same-budget" (the unchanged recipe at the
# ablations' training budget) is added by itself whenever an ablation runs.
PRIOR_VARIANTS: dict[str, tuple[str, dict]] = {
    "same-budget": ("Ours (same recipe, {steps} steps)", {}),
    "no-kcca": ("Ours w/o KCCA (plain attention, {steps} steps)", {"use_kcca": False}),
    "no-lower-body": ("Ours w/o lower-body features ({steps} steps)", {"use_lower_body": False}),
}
METHODS: tuple[str, ...] = (*BASELINES, *PRIOR_VARIANTS)  # every comparison, in table order


def _show(v) -> str:
    return "all" if v is None else str(v)


def _setting(default, help: str, *, full=MISSING, quick=MISSING):
    """A field of EvalSettings. With ``full`` / ``quick``, its default None stands
    for a value that depends on ``--quick`` (:meth:`EvalSettings.resolved`)."""
    meta = {"help": help}
    if full is not MISSING:
        meta["resolve"] = (full, quick)
        meta["help"] = f"{help} (default: {_show(full)}; with --quick: {_show(quick)})"
    return field(default=default, metadata=meta)


def _option(name: str):
    """A sampler knob: the session option's default and description."""
    return _setting(options.default(name), options.describe(name))


@dataclass(frozen=True)
class EvalSettings:
    """Knobs of an evaluation; ``None`` entries take the quick / full default (:meth:`resolved`)."""

    quick: bool = _setting(False, "a subset: 20 test clips of <= 300 frames, 2 seeds, small training budgets")
    clips: int | None = _setting(None, "test clips evaluated", full=None, quick=20)
    seeds: int | None = _setting(None, "samples per body", full=3, quick=2)
    max_frames: int | None = _setting(None, "frames per clip", full=None, quick=300)
    commit: int = _option("commit")
    steps: int = _option("steps")
    sampler: Sampler = _option("sampler")
    guidance: float = _option("guidance")
    history_weight: float = _option("history_weight")
    baselines: tuple[str, ...] = _setting(tuple(m for m in METHODS if m != "same-budget"),
                                          f"comma list of {', '.join(METHODS)} (or 'none')")
    baseline_steps: int | None = _setting(None, "train_prior steps of the prior variants", full=300, quick=30)
    ae_steps: int | None = _setting(None, "FID autoencoder training steps", full=1500, quick=300)
    regressor_steps: int | None = _setting(None, "Body2Hands-like regressor training steps", full=1000, quick=200)
    fid_model: str | None = _setting(None, "a trained motion autoencoder directory to use instead of training one")
    student: str | None = _setting(None, "the distilled student to evaluate (a `handprior train student` output's "
                                         "student/ directory; default: the bundled one where it fits the model)")
    device: str = _setting("auto", "auto, cpu, cuda")
    precision: str = _setting("float32", "what the model computes in: float32 (the reference), bfloat16, float16 "
                                         "(CUDA), auto (as the server: bfloat16 on a CPU with native bf16)")
    # Small models on a shared CPU run best on one thread.
    threads: int | None = _setting(None, "CPU threads", full=1, quick=1)
    sweep: bool = _setting(False, "also sampler / guidance / commit against speed (sweep.md)")
    sweep_clips: int | None = _setting(None, "clips of the sweep", full=8, quick=6)
    wild: bool = _setting(False, "also in-the-wild inputs: another rig via BVH, upper body only (wild.md)")
    wild_clips: int | None = _setting(None, "clips of the in-the-wild runs", full=4, quick=2)
    captured: str | None = _setting(None, "a folder of BVH clips with captured fingers, any rig: compare the "
                                          "model's hands with them (captured.md, eval/captured.py); --data then "
                                          "only supplies the mean-pose baseline and may be left out")
    controllability: bool = _setting(False, "also the control adapters (controllability.md): measured fist tightness "
                                            "per requested level with Spearman, the text match rate against the prior "
                                            "alone (and --end-to-end), and the prior's metrics with the adapters "
                                            "loaded and off, and with controls applied")
    adapters: tuple[str, ...] = _setting((), "control adapter directories for --controllability (default: the "
                                             "bundled ones, which fit the bundled prior only)")
    control_windows: int | None = _setting(None, "test bodies per requested level or prompt (--controllability)",
                                           full=32, quick=8)
    control_rollout: int = _setting(3, "windows streamed per test body of --controllability (the first continues "
                                       "the ground-truth history and is not measured when more than 1)")
    control_guidance: float | None = _setting(None, "control guidance of the controlled runs, separate from "
                                                    "--guidance (--controllability; default: each kind's, "
                                                    + ", ".join(f"{k} {v:g}" for k, v in DEFAULT_CONTROL_GUIDANCE.items())
                                                    + ")")
    end_to_end: str | None = _setting(None, "a run directory of `handprior train adapter --control text "
                                            "--end-to-end`: its text match rate joins the table (the paper's "
                                            "'Ours (end-to-end)' row)")
    plots: bool = _setting(True, "write the PNG plots")
    seed: int = _setting(0, "the first seed; seed + k is sample k of every body")

    def __post_init__(self) -> None:
        object.__setattr__(self, "baselines", tuple(self.baselines))
        unknown = [b for b in self.baselines if b not in METHODS]
        if unknown:
            raise ValueError(f"unknown baselines {', '.join(unknown)}; known: {', '.join(METHODS)}")
        for f in fields(self):
            value = getattr(self, f.name)
            if "resolve" in f.metadata and value is not None and (isinstance(value, bool) or value < 1):
                raise ValueError(f"{f.name} must be an integer >= 1, got {value!r}")
        self.session_options().validate()
        if self.control_guidance is not None:
            ControlRequest(guidance=self.control_guidance).checked_guidance()
        if isinstance(self.control_rollout, bool) or self.control_rollout < 1:
            raise ValueError(f"control_rollout must be an integer >= 1, got {self.control_rollout!r}")

    def resolved(self) -> "EvalSettings":
        """Every ``None`` replaced by its full or ``--quick`` default."""
        pick = {f.name: f.metadata["resolve"][1 if self.quick else 0] for f in fields(self)
                if "resolve" in f.metadata and getattr(self, f.name) is None}
        return replace(self, **pick)

    def session_options(self) -> SessionOptions:
        return SessionOptions(commit=self.commit, steps=self.steps, sampler=self.sampler, guidance=self.guidance,
                              history_weight=self.history_weight)
