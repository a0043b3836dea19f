"""Distillation of the prior into a few-step, single-branch student (issue 11).

The teacher is the bundled prior under its default sampler: guided DDIM over
``teacher_steps`` entries, each entry two denoiser passes (conditional and
unconditional, paper eq. 9). The student is a :class:`HandPrior` of the same
architecture with ``guidance_input`` (the guidance scale is an input), trained
to do in ``steps`` single passes what the teacher does in ``2 * teacher_steps``:

- **guidance distillation** (Meng et al. 2023): one pass, the guidance scale
  ``w ~ U[guidance_lo, guidance_hi]`` as an input, matches the teacher's guided
  combination at that ``w``;
- **step distillation** (progressive distillation, Salimans & Ho 2022, with the
  whole factor ``teacher_steps / steps`` in one stage): the student's entry k
  sits on the teacher's entry j = (k + 1) r - 1 (r = teacher_steps / steps). From
  x_t ~ q(x_t | x0) at that entry, the teacher runs its r guided DDIM steps to
  entry j - r; the student's target is the x0 whose single DDIM step from x_t
  lands on the same point (``_single_step_target``). At the last entry the
  teacher's r steps end on x0 itself, which is the target.

The student starts as a copy of the teacher (its guidance embedding zero, so it
first equals the teacher's conditional branch), and the condition encoder
(:meth:`HandPrior.encoder_parameter_names`) stays frozen: student and teacher
share every window's condition, so the engine encodes a window once whichever
runs it. Conditions are drawn as in the prior's training (cold starts and
truncated futures included, so streaming with small commits stays in
distribution) but never null: the student has no unconditional branch.

The student is a checkpoint like any other (``student/``: safetensors, config,
checksum, licence). Its ``meta["distillation"]`` names the teacher by checksum,
the sampler it replaces, its own timesteps and the guidance range it was trained
on; the engine serves it only beside that teacher (engine/student.py).

Layout of ``out_dir``::

    distill_config.json   the run's DistillConfig (resume continues with it)
    student/              the student checkpoint (EMA weights), latest
    state/                resume state (student, EMA, optimizer)
    train_log.jsonl       one JSON record per logged step and validation
    loss_curve.png        training and validation loss
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from handprior_runtime.core import skeleton as sk
from handprior_runtime.data.dataset import HandWindowDataset, batch_indices
from handprior_runtime.dataclass_cli import add_fields, check_choice, given
from handprior_runtime.engine import samplers
from handprior_runtime.engine.options import DEFAULTS, SessionOptions
from handprior_runtime.engine.samplers import schedule_over
from handprior_runtime.model.checkpoint import LoadedModel, load_checkpoint, save_checkpoint
from handprior_runtime.model.diffusion import CosineSchedule
from handprior_runtime.model.network import Condition, HandPrior, hold_future, sample_condition_masks, with_wrists
from handprior_runtime.model.train_state import check_run_dir, load_train_state, save_train_state
from handprior_runtime.model.training import (
    HistoryPredictor,
    derived_seed,
    plot_loss_curve,
    rollout_history,
    swap_fingers,
    truncate_log,
    window_batch,
)

STUDENT_DIR = "student"
STATE_DIR = "state"
LOG_FILE = "train_log.jsonl"
CURVE_FILE = "loss_curve.png"
CONFIG_FILE = "distill_config.json"
META_KEY = "distillation"
WRIST_HISTORIES = ("stream", "captured")  # DistillConfig.wrist_history


@dataclass(frozen=True)
class DistillConfig:
    """Every knob of a distillation run (``handprior train student`` has one flag per field)."""

    steps: int = 2  # the student's sampler steps (denoiser passes per window)
    teacher_steps: int = DEFAULTS.steps  # a prior teacher's DDIM steps (its default sampler; a student teacher has its own)
    guidance_lo: float = 1.0  # guidance scales the student is trained for
    guidance_hi: float = 3.0
    train_steps: int = 1500  # optimizer steps
    batch_size: int = 32
    lr: float = 2e-4
    weight_decay: float = 0.0
    ema_decay: float = 0.995
    # Weight of the temporal-derivative terms (1st to 3rd frame differences of x0
    # against the target's): a plain MSE leaves a few-step student's error white,
    # which the third differences (jerk) amplify 20x; measured in README.
    derivative_weight: float = 0.0
    # Weight of an MSE term from the student's wrists to the window's captured
    # wrists (the training data's, not the teacher's): its minimiser is the
    # conditional mean of the wrist given the body and history, so the student's
    # wrist moves from the teacher's sample toward a regressor's, where the body
    # says most of what the wrist does (measured in README, "The distilled sampler").
    wrist_data_weight: float = 0.0
    # A second prior (or student) of the same sampler whose samples are the wrists'
    # targets, the teacher's staying the fingers' (``with_wrists``): a teacher trained
    # with squared error on the fingers follows the captured flexion but turns the
    # wrists away, where the L1 student's wrists are below the straight wrist on the
    # captured clips. Measured (README, "Fingers from one teacher, wrists from
    # another"): the opener fingers still turn the student's wrists.
    wrist_teacher: str = ""
    # The history the wrist teacher sees: the student's ("stream"), or the window's
    # captured history's fingers with the stream's wrists ("captured"), so the
    # student learns the wrists its wrist teacher gives the data's fingers whatever
    # fingers its own stream (or --finger-swap) puts in its history: a student's
    # opener fingers turned the wrist teacher's wrists, and so its own.
    wrist_history: str = field(default="stream", metadata={"choices": WRIST_HISTORIES})
    # Fraction of windows whose history's (and window's) fingers are another
    # window's, each keeping its own body and wrists (training.swap_fingers), for
    # the student and the teacher; with wrist_history "captured" the wrist teacher
    # still sees the window's own fingers, so the student's wrists learn not to
    # follow its history's fingers.
    finger_swap: float = 0.0
    init: str = ""  # start from this student checkpoint (same teacher and architecture) instead of the teacher
    # With init: a student of an earlier version of the teacher (the teacher since
    # fine-tuned) takes the teacher's condition encoder and settings in place of its
    # own, so one 1-pass run against the fine-tuned prior (20 min here) stands in for
    # the four runs from scratch (56): measured, it keeps their MPJPE and Root Error
    # gains but not their FID and diversity (README, "The distilled sampler").
    adopt_encoder: bool = False
    # Fraction of windows whose history is the student's own: the frames a stream
    # would have committed from the student's sampler (default guidance) on the
    # window P to L frames earlier (training.own_history, as the prior's
    # --own-history). The prior trained so follows the capture's flexion better;
    # a student distilled on the captured history alone did not keep that.
    own_history: float = 0.0
    # Windows of that stream (more than 1: training.rollout_history, the history
    # after 1 to this many windows of the student's own, so it meets the drift a
    # long stream's own fingers build up; 1: one window, as above).
    history_windows: int = 1
    seed: int = 0
    log_every: int = 25
    ckpt_every: int = 100
    val_every: int = 250
    val_windows: int = 64  # test windows of each validation (fixed noise and guidance)
    threads: int = 2
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in ("steps", "teacher_steps", "train_steps", "batch_size", "log_every", "ckpt_every", "val_every",
                     "val_windows", "threads", "history_windows"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.guidance_lo <= self.guidance_hi:
            raise ValueError(f"need 0 <= guidance_lo <= guidance_hi, got {self.guidance_lo}, {self.guidance_hi}")
        for name in ("derivative_weight", "wrist_data_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("own_history", "finger_swap"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        check_choice("wrist_history", self.wrist_history, WRIST_HISTORIES)
        if self.wrist_history != "stream" and not self.wrist_teacher:
            raise ValueError("wrist_history 'captured' needs a wrist_teacher")
        if not self.lr > 0 or not 0 <= self.ema_decay < 1:
            raise ValueError(f"need lr > 0 and ema_decay in [0, 1), got {self.lr}, {self.ema_decay}")


# --------------------------------------------------------------------------- teachers, schedules and targets


@dataclass
class Teacher:
    """The sampler a student learns to shortcut: the prior under guided DDIM (two
    branches per entry), or an earlier student (one pass, guidance as an input)."""

    model: HandPrior
    timesteps: list[int]  # model steps of its entries, ascending
    prior_checksum: str  # the prior at the root of the chain (what the engine checks)
    checksum: str  # this model's own
    guidance_range: tuple[float, float] | None = None  # students only

    @property
    def schedule(self) -> CosineSchedule:
        return schedule_over(self.timesteps)

    def x0(self, z: torch.Tensor, t: torch.Tensor, cond: Condition, null: Condition, w: torch.Tensor) -> torch.Tensor:
        """The guided x0 prediction at guidance ``w`` (B,)."""
        if self.model.config.guidance_input:
            return self.model.denoise(z, t, cond, guidance=w)
        both = Condition.cat([cond, null])
        return samplers.combine_guidance(self.model.denoise(torch.cat([z, z]), torch.cat([t, t]), both), w)


@dataclass(frozen=True)
class DistillationRecord:
    """What a student's ``meta["distillation"]`` says about how to run it."""

    teacher: str  # checksum of the prior at the root of its chain
    timesteps: list[int]  # model steps of its entries, ascending
    guidance_range: tuple[float, float]


def distillation_record(loaded: LoadedModel, where: str | Path) -> DistillationRecord:
    """The record of a student checkpoint; ValueError naming ``where`` if it is not one."""
    d = loaded.meta.get(META_KEY)
    if not loaded.config.guidance_input or not isinstance(d, dict):
        raise ValueError(f"{where}: not a distilled student (no guidance input or no distillation record)")
    try:
        lo, hi = (float(x) for x in d["guidance_range"])
        return DistillationRecord(str(d["teacher"]), [int(t) for t in d["timesteps"]], (lo, hi))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{where}: malformed distillation record ({e})") from None


def load_teacher(directory: str | Path, teacher_steps: int, device: torch.device) -> tuple[Teacher, LoadedModel]:
    """A prior (its guided DDIM over ``teacher_steps`` entries) or a student (its own entries)."""
    loaded = load_checkpoint(directory, device)
    model = loaded.model.eval().requires_grad_(False)
    if loaded.config.guidance_input:
        rec = distillation_record(loaded, directory)
        return Teacher(model, rec.timesteps, rec.teacher, loaded.meta["checksum"], rec.guidance_range), loaded
    timesteps = samplers.schedule_for(teacher_steps).timesteps.tolist()
    return Teacher(model, timesteps, loaded.meta["checksum"], loaded.meta["checksum"]), loaded


def check_guidance_range(teacher: Teacher, config: DistillConfig, what: str) -> None:
    """ValueError if a student ``teacher`` was not trained for the run's guidance range."""
    if teacher.guidance_range is not None:
        lo, hi = teacher.guidance_range
        if config.guidance_lo < lo or config.guidance_hi > hi:
            raise ValueError(f"{what} was trained for guidance in [{lo}, {hi}]; "
                             f"the range [{config.guidance_lo}, {config.guidance_hi}] leaves it")


def student_timesteps(teacher_timesteps: list[int], steps: int) -> list[int]:
    """The model steps of the student's entries: every r-th entry of the teacher's
    (r = len / steps), ending on its noisiest."""
    r = len(teacher_timesteps) // steps
    return [teacher_timesteps[(k + 1) * r - 1] for k in range(steps)]


def _single_step_target(x_t: torch.Tensor, z: torch.Tensor, ab: torch.Tensor, ab_next: torch.Tensor) -> torch.Tensor:
    """The x0 whose deterministic DDIM step from x_t (signal level ab) lands on z (level
    ab_next): z = sqrt(ab') x0 + sqrt(1 - ab') (x_t - sqrt(ab) x0) / sqrt(1 - ab)."""
    c = ((1 - ab_next) / (1 - ab)).sqrt()
    return (z - c * x_t) / (ab_next.sqrt() - c * ab.sqrt())


@torch.no_grad()
def teacher_targets(teacher: Teacher, cond: Condition, null: Condition, x_t: torch.Tensor, entry: torch.Tensor,
                    guidance: torch.Tensor, steps: int) -> torch.Tensor:
    """The x0 targets (B, L, 192) of a ``steps``-entry student for x_t at its entries
    ``entry`` (B,) long (x_t at the matching teacher entry)."""
    sched = teacher.schedule
    r = sched.num_steps // steps
    j = (entry + 1) * r - 1  # the teacher entry of each row
    z = x_t
    for n in range(r):
        e = j - n
        x0 = teacher.x0(z, sched.timesteps[e], cond, null, guidance)
        z = torch.where((e == 0).view(-1, 1, 1), x0, sched.ddim_step(z, e, x0))
    shape = (-1, 1, 1)
    last = entry == 0
    ab = sched.alpha_bar[j].view(shape)
    ab_next = sched.alpha_bar[(j - r).clamp(min=0)].view(shape)
    # At the last entry the teacher's steps end on x0: that is the target itself.
    return torch.where(last.view(shape), z, _single_step_target(x_t, z, ab, ab_next))


@torch.no_grad()
def sample_with(teacher: Teacher, cond: Condition, null: Condition, x_T: torch.Tensor,
                guidance: torch.Tensor) -> torch.Tensor:
    """A teacher's (or student's) deterministic sampler from x_T."""
    opts = SessionOptions(sampler="ddim", steps=len(teacher.timesteps), eta=0.0)
    return samplers.sample(lambda x, t: teacher.x0(x, t, cond, null, guidance), x_T, opts, schedule=teacher.schedule)


def student_history(student: Teacher) -> HistoryPredictor:
    """A student's own prediction of a window (``training.own_history``): its
    sampler from the noise, at the default guidance, as a stream runs it."""
    def predict(noise: torch.Tensor, prev: dict) -> torch.Tensor:
        cond = student.model.encode_condition(prev["body"], prev["history"])
        w = torch.full((noise.shape[0],), DEFAULTS.guidance, device=noise.device)
        return sample_with(student, cond, cond, noise, w)  # a student has no null branch
    return predict


def distillation_loss(x0: torch.Tensor, target: torch.Tensor, derivative_weight: float = 0.0) -> torch.Tensor:
    """MSE to the target, plus ``derivative_weight`` times the MSE of the 1st, 2nd and
    3rd differences over the window's frames (axis 1)."""
    loss = torch.nn.functional.mse_loss(x0, target)
    if derivative_weight > 0:
        a, b = x0, target
        for _ in range(3):
            a, b = a.diff(dim=1), b.diff(dim=1)
            loss = loss + derivative_weight * torch.nn.functional.mse_loss(a, b)
    return loss


@torch.no_grad()
def wrist_targets(wrist_teacher: Teacher, cond: Condition, x_t: torch.Tensor, entry: torch.Tensor,
                  guidance: torch.Tensor, student_entries: list[int], steps: int) -> torch.Tensor:
    """A wrist teacher's x0 targets for x_t at the student's entries: a teacher of the
    teacher's sampler runs its steps (``teacher_targets``); an earlier student of the
    student's own entries is one pass of it, its x0 from x_t (its single step lands
    where it says, so that x0 is the target)."""
    null = wrist_teacher.model.null_like(cond)  # a student's x0 leaves it out
    if wrist_teacher.timesteps == student_entries:
        t = torch.as_tensor(student_entries, device=x_t.device)[entry]
        return wrist_teacher.x0(x_t, t, cond, null, guidance)
    return teacher_targets(wrist_teacher, cond, null, x_t, entry, guidance, steps)


def wrist_mse(x0: torch.Tensor, hands: torch.Tensor) -> torch.Tensor:
    """MSE over the two wrists' 6D entries of (B, L, 192) hand windows."""
    wrists = list(sk.HAND_WRISTS)
    return torch.nn.functional.mse_loss(x0.unflatten(-1, (-1, 6))[:, :, wrists], hands.unflatten(-1, (-1, 6))[:, :, wrists])


# --------------------------------------------------------------------------- the student


def make_student(teacher: HandPrior, seed: int = 0) -> HandPrior:
    """A guidance-input copy of ``teacher`` (a prior's: equal to its conditional branch at first);
    ``seed`` draws the guidance embedding's first layer."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        student = HandPrior(teacher.config.replace(guidance_input=True))
    missing, unexpected = student.load_state_dict(teacher.state_dict(), strict=False)
    if unexpected or any(not k.startswith("g_mlp.") for k in missing):
        raise RuntimeError(f"student and teacher differ beyond the guidance input: {missing} {unexpected}")
    return student


def freeze_encoder(student: HandPrior) -> list[torch.nn.Parameter]:
    """Freeze the condition encoder; return the parameters that still train."""
    frozen = set(student.encoder_parameter_names())
    trainable = []
    for name, p in student.named_parameters():
        p.requires_grad_(name not in frozen)
        if name not in frozen:
            trainable.append(p)
    return trainable


def encoders_match(student: HandPrior, teacher: HandPrior) -> bool:
    """Whether the student's condition encoder is its teacher's, bit for bit."""
    s, t = dict(student.named_parameters()), dict(teacher.named_parameters())
    return all(torch.equal(s[n], t[n]) for n in teacher.encoder_parameter_names())


@torch.no_grad()
def take_teacher_encoder(student: HandPrior, teacher: HandPrior) -> None:
    """Copy the teacher's condition encoder into ``student`` (DistillConfig.adopt_encoder)."""
    s, t = dict(student.named_parameters()), dict(teacher.named_parameters())
    for name in teacher.encoder_parameter_names():
        s[name].copy_(t[name])


def distillation_meta(teacher: Teacher, loaded: LoadedModel, config: DistillConfig, step: int,
                      val: dict | None, wrist_teacher: Teacher | None = None) -> dict:
    """What the student's checkpoint says about itself (``meta``)."""
    return {
        META_KEY: {
            "teacher": teacher.prior_checksum,
            "distilled_from": teacher.checksum,
            "teacher_timesteps": teacher.timesteps,
            "timesteps": student_timesteps(teacher.timesteps, config.steps),
            "guidance_range": [config.guidance_lo, config.guidance_hi],
            **({"wrists_from": wrist_teacher.checksum} if wrist_teacher is not None else {}),
            "method": "progressive distillation (one stage per run) with guidance distillation; frozen condition encoder",
            "train": asdict(config),
            "step": step,
            "validation": val,
        },
        "licence": loaded.meta.get("licence"),
        "attribution": loaded.meta.get("attribution"),
        "dataset": loaded.meta.get("dataset"),
    }


# --------------------------------------------------------------------------- training


@dataclass
class DistillResult:
    out_dir: Path
    student_dir: Path
    step: int
    train_loss: float | None


@torch.no_grad()
def validate(student: Teacher, teacher: Teacher, ds: HandWindowDataset, config: DistillConfig) -> dict:
    """On fixed test windows, fixed initial noise and the default guidance: the
    student's and the teacher's samples, their gap and their errors to the data."""
    n = min(config.val_windows, len(ds))
    idx = np.linspace(0, len(ds) - 1, n).round().astype(np.int64)
    dev = next(student.model.parameters()).device
    b = window_batch(ds, idx, dev)
    g = torch.Generator().manual_seed(config.seed + 12345)
    x_T = torch.randn(b["hands"].shape, generator=g).to(dev)
    cond = teacher.model.encode_condition(b["body"], b["history"])
    null = teacher.model.null_like(cond)
    w = torch.full((n,), DEFAULTS.guidance, device=dev)
    s = sample_with(student, cond, null, x_T, w)
    t = sample_with(teacher, cond, null, x_T, w)
    return {"student_teacher_l1": float((s - t).abs().mean()), "student_data_l1": float((s - b["hands"]).abs().mean()),
            "teacher_data_l1": float((t - b["hands"]).abs().mean()),
            # Spread over windows of each sample set: a collapsed student loses it.
            "student_std": float(s.std(0).mean()), "teacher_std": float(t.std(0).mean())}


def train_student(teacher_dir: str | Path, data_dir: str | Path, out_dir: str | Path,
                  config: DistillConfig | None = None, *, resume: bool = False, overwrite: bool = False,
                  stop_at: int | None = None, progress: bool = True) -> DistillResult:
    """Distil the prior in ``teacher_dir`` into a student in ``out_dir/student`` (module docstring)."""
    from tqdm import tqdm

    out_dir, data_dir = Path(out_dir), Path(data_dir)
    saved_path = out_dir / CONFIG_FILE
    has_state = check_run_dir(out_dir, out_dir / STATE_DIR / "state.json", "a distillation run",
                              resume=resume, overwrite=overwrite)
    if resume and config is None:
        config = saved_config(out_dir)
    c = config or DistillConfig()

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(c.threads)
    try:
        dev = torch.device(c.device)
        teacher, loaded = load_teacher(teacher_dir, c.teacher_steps, dev)
        n_teacher = len(teacher.timesteps)
        if n_teacher % c.steps or n_teacher == c.steps:
            raise ValueError(f"the student's steps ({c.steps}) must divide the teacher's {n_teacher} entries, and be fewer")
        check_guidance_range(teacher, c, "the teacher student")
        wrist_teacher = None
        if c.wrist_teacher:
            wrist_teacher, wloaded = load_teacher(c.wrist_teacher, c.teacher_steps, dev)
            w_cfg, t_cfg = wloaded.config, loaded.config
            own_entries = student_timesteps(teacher.timesteps, c.steps)
            if wrist_teacher.timesteps not in (teacher.timesteps, own_entries) or (
                    w_cfg.window_frames, w_cfg.history_frames) != (t_cfg.window_frames, t_cfg.history_frames):
                raise ValueError(f"{c.wrist_teacher}: the wrist teacher's sampler entries must be the teacher's "
                                 f"{teacher.timesteps} or the student's {own_entries}, and its window and history "
                                 f"lengths the teacher's")
            check_guidance_range(wrist_teacher, c, f"{c.wrist_teacher}: the wrist teacher")
        pcfg = loaded.config
        train_ds = HandWindowDataset(data_dir, "train", pcfg.history_frames, pcfg.window_frames)
        test_ds = HandWindowDataset(data_dir, "test", pcfg.history_frames, pcfg.window_frames)
        if len(train_ds) == 0 or len(test_ds) == 0:
            raise ValueError(f"{data_dir}: need windows in both the train and the test split")

        if c.init:
            start = load_checkpoint(c.init, dev).model
            mine, theirs = start.config.replace(guidance_input=False), teacher.model.config.replace(guidance_input=False)
            if not start.config.guidance_input or mine.architecture() != theirs.architecture():
                raise ValueError(f"{c.init}: not a student of the teacher's architecture")
            if mine != theirs or not encoders_match(start, teacher.model):
                if not c.adopt_encoder:
                    raise ValueError(f"{c.init}: a student of another version of this teacher (its condition encoder "
                                     f"or training settings differ); --adopt-encoder gives it the teacher's")
                take_teacher_encoder(start, teacher.model)
            start.config = teacher.model.config.replace(guidance_input=True)  # the teacher's settings, as make_student's
            student = start.train(False).requires_grad_(True)
        else:
            student = make_student(teacher.model, c.seed).to(dev)
        trainable = freeze_encoder(student)
        ema = copy.deepcopy(student).eval().requires_grad_(False)
        opt = torch.optim.AdamW(trainable, lr=c.lr, weight_decay=c.weight_decay)
        out_dir.mkdir(parents=True, exist_ok=True)
        start, records = 0, []
        if resume and has_state:
            doc, modules = load_train_state(out_dir / STATE_DIR, "state", opt, dev)
            student.load_state_dict(modules["student"])
            ema.load_state_dict(modules["ema"])
            start = int(doc["step"])
            records = truncate_log(out_dir / LOG_FILE, start)
        else:
            (out_dir / LOG_FILE).write_text("")
        saved_path.write_text(json.dumps({"config": asdict(c), "teacher": str(teacher_dir), "data": str(data_dir)},
                                         indent=1) + "\n")

        last_val: dict | None = None

        def save(step: int) -> None:
            save_checkpoint(out_dir / STUDENT_DIR, ema, train_ds.stats, distillation_meta(teacher, loaded, c, step, last_val,
                                                                                      wrist_teacher))
            save_train_state(out_dir / STATE_DIR, "state", {"student": student, "ema": ema}, opt, {"step": step})
            plot_loss_curve(records, out_dir / CURVE_FILE)

        def log(rec: dict) -> None:
            records.append(rec)
            with open(out_dir / LOG_FILE, "a") as f:
                f.write(json.dumps(rec) + "\n")

        # Dropout off: the student matches a deterministic teacher, and its
        # frozen encoder must compute exactly the teacher's conditions.
        student.eval()
        no_uncond = pcfg.replace(p_uncond=0.0)
        sched = teacher.schedule
        r = n_teacher // c.steps
        student_sampler = Teacher(ema, student_timesteps(teacher.timesteps, c.steps), teacher.prior_checksum, "")
        own = student_history(Teacher(student, student_sampler.timesteps, teacher.prior_checksum, ""))
        end = c.train_steps if stop_at is None else min(stop_at, c.train_steps)
        bar = tqdm(total=c.train_steps, initial=start, disable=not progress, desc="student", dynamic_ncols=True)
        acc, acc_n, last = 0.0, 0, None
        step = start
        t_log = time.perf_counter()
        for step in range(start, end):
            for group in opt.param_groups:  # cosine decay to 10%
                group["lr"] = c.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / c.train_steps)))
            idx = batch_indices(len(train_ds), c.batch_size, step, c.seed)
            b = window_batch(train_ds, idx, dev)
            B = len(idx)
            gen = torch.Generator().manual_seed(derived_seed(c.seed, step))
            _, keep_hist, known = sample_condition_masks(no_uncond, B, gen, dev)
            entry = torch.randint(0, c.steps, (B,), generator=gen).to(dev)
            w = (c.guidance_lo + (c.guidance_hi - c.guidance_lo) * torch.rand(B, generator=gen)).to(dev)
            noise = torch.randn(b["hands"].shape, generator=gen).to(dev)
            captured = b["history"]
            if c.own_history > 0:  # drawn after the others, so runs without it keep their trajectory
                b["history"] = rollout_history(own, train_ds, idx, b["history"], c.own_history, c.history_windows,
                                               gen, dev)
            if c.finger_swap > 0:  # drawn last, as the prior's
                b["history"], b["hands"], _ = swap_fingers(b["history"], b["hands"], c.finger_swap, gen)
            with torch.no_grad():
                body = hold_future(b["body"], known)
                cond = teacher.model.encode_condition(body, b["history"], keep_history=keep_hist)
                null = teacher.model.null_like(cond)
                teacher_entry = (entry + 1) * r - 1
                x_t = sched.q_sample(b["hands"], teacher_entry, noise)
                target = teacher_targets(teacher, cond, null, x_t, entry, w, c.steps)
                if wrist_teacher is not None:  # its own encoder on the same window
                    whist = with_wrists(captured, b["history"]) if c.wrist_history == "captured" else b["history"]
                    wcond = wrist_teacher.model.encode_condition(body, whist, keep_history=keep_hist)
                    target = with_wrists(target, wrist_targets(wrist_teacher, wcond, x_t, entry, w,
                                                               student_sampler.timesteps, c.steps))
            x0 = student.denoise(x_t, sched.timesteps[teacher_entry], cond, guidance=w)
            loss = distillation_loss(x0, target, c.derivative_weight)
            if c.wrist_data_weight > 0:
                loss = loss + c.wrist_data_weight * wrist_mse(x0, b["hands"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trainable, 1.0)
            opt.step()
            done = step + 1
            with torch.no_grad():
                decay = min(c.ema_decay, (1 + done) / (10 + done))
                for pe, pm in zip(ema.parameters(), student.parameters()):
                    pe.lerp_(pm, 1.0 - decay)
            acc += float(loss.detach())
            acc_n += 1
            if done % c.log_every == 0 or done == end:
                last = acc / acc_n
                if not math.isfinite(last):
                    raise FloatingPointError(f"non-finite distillation loss {last} at step {done}; lower lr")
                now = time.perf_counter()
                log({"kind": "train", "step": done, "loss": last, "lr": opt.param_groups[0]["lr"],
                     "windows_per_s": acc_n * B / max(now - t_log, 1e-9)})
                t_log = now
                acc, acc_n = 0.0, 0
                bar.set_postfix(loss=f"{last:.5f}", refresh=False)
            if done % c.val_every == 0 or done == c.train_steps:
                last_val = validate(student_sampler, teacher, test_ds, c)
                log({"kind": "val", "step": done, "loss": last_val["student_teacher_l1"], **last_val})
                if progress:
                    bar.write(f"step {done}: student-teacher L1 {last_val['student_teacher_l1']:.4f}, "
                              f"data L1 student {last_val['student_data_l1']:.4f} / teacher {last_val['teacher_data_l1']:.4f}")
            if done % c.ckpt_every == 0 or done == end:
                save(done)
            bar.update(1)
            step = done
        bar.close()
        if step == start and not (out_dir / STUDENT_DIR).is_dir():
            save(step)
        if not encoders_match(ema, teacher.model):
            raise RuntimeError("the student's condition encoder changed during distillation (it must stay frozen)")
        return DistillResult(out_dir, out_dir / STUDENT_DIR, step, last)
    finally:
        torch.set_num_threads(prev_threads)


# --------------------------------------------------------------------------- CLI


STUDENT_HELP = "distil a prior into a few-step student (guidance as an input)"


def add_student_arguments(p) -> None:
    """The flags of ``handprior train student`` (one per DistillConfig field)."""
    p.add_argument("--teacher", required=True, help="prior checkpoint directory (e.g. handprior_runtime/assets/default_model)")
    p.add_argument("--data", required=True, help="data directory from `handprior data build`")
    p.add_argument("--out", required=True, help="output directory (student/, state/, loss_curve.png)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--overwrite", action="store_true", help="start over in an --out that holds a run")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_fields(p, DistillConfig)


def saved_config(out_dir: str | Path) -> DistillConfig | None:
    """The DistillConfig a run in ``out_dir`` was started (or last resumed) with
    (None where it saved none), as ``training.load_train_config``."""
    path = Path(out_dir) / CONFIG_FILE
    return DistillConfig(**json.loads(path.read_text())["config"]) if path.is_file() else None


def run_student_command(args) -> int:
    import sys

    flags = given(args, DistillConfig)
    try:
        # --resume continues with the run's saved config; flags given with it change it, as
        # `handprior train prior --resume` does (e.g. a larger --train-steps).
        saved = saved_config(args.out) if args.resume else None
        config = replace(saved, **flags) if saved else DistillConfig(**flags)
        res = train_student(args.teacher, args.data, args.out, config, resume=args.resume, overwrite=args.overwrite,
                            progress=not args.quiet)
    except (ValueError, FileNotFoundError, FileExistsError, RuntimeError) as e:
        print(f"handprior train student: error: {e}", file=sys.stderr)
        return 2
    print(f"student: {res.student_dir} (step {res.step}, loss {res.train_loss})")
    return 0
