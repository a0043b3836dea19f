"""The engine: sessions in, hand frames out, every due window batched.

The loop is three calls (vLLM v1 ``EngineCore.step``)::

    plan = scheduler.schedule()      # which windows step now (bookkeeping)
    out  = runner.execute(plan)      # one batched denoiser call (tensors)
    done = scheduler.update(plan)    # finished windows go back to their sessions

It runs on a background thread for the server (:meth:`Engine.start`) or inline
for batch completion (:meth:`Engine.run_until_idle`).
"""

from __future__ import annotations

import hashlib
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from handprior_runtime.core.constants import HAND_DIM, HAND_STATE_JOINTS, HISTORY_FRAMES, ROT6D, WINDOW_FRAMES
from handprior_runtime.engine import guided_call, precision, samplers
from handprior_runtime.engine.control_adapters import EngineControls, load_controls
from handprior_runtime.engine.controls import ControlRequest, ControlsAck, SessionControls, unchanged
from handprior_runtime.engine.backends import Backend, OnnxBackend, TorchBackend, pick_device, set_cpu_threads
from handprior_runtime.engine.cache import cache_root
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.engine.scheduler import Plan, Scheduler, SchedulerConfig
from handprior_runtime.engine.student import Student, load_student, smooth_over_frames
from handprior_runtime.engine.session import (
    HandFrames,
    RigSpec,
    SessionError,
    StreamSession,
    WindowRequest,
    build_rig,
)
from handprior_runtime.model.checkpoint import LoadedModel, load_checkpoint
from handprior_runtime.model.diffusion import CosineSchedule

BUNDLED_MODEL = Path(__file__).parents[1] / "assets" / "default_model"


@dataclass(frozen=True)
class EngineConfig:
    device: str = "auto"  # auto | cpu | cuda
    backend: str = "auto"  # auto | torch | onnx (auto = torch: faster on CPU by measurement, and on CUDA)
    max_batch: int = 64  # windows per batched denoiser call
    max_wait_ms: float = 2.0  # how long a new window may wait for others to join
    threads: int | None = None  # CPU intra-op threads (default: cores)
    # float32 | bfloat16 | float16 (CUDA) | auto: bfloat16 on a CPU with native bf16
    # (engine/precision.py; the compiled denoiser about 2x faster there, README, speed).
    precision: str = "float32"
    # Compiled denoisers (engine/aot.py): none | cached | aot | auto | torch. A package
    # built ahead of time by inductor runs the denoiser 1.1-1.3x faster on the CPU at
    # 16-128 windows a call and about 2x at one (README, speed); 'auto' builds a
    # missing one in the background.
    compile: str = "none"
    onnx_dir: str | None = None  # where ONNX graphs are cached (default: a temp dir per model hash)
    max_sessions: int = 256
    # Control adapter directories (engine/control_adapters.py): None, the bundled
    # defaults where they fit the prior; (): none.
    adapters: tuple[str, ...] | None = None
    # The distilled student (engine/student.py): None, the bundled one where it was
    # distilled from the prior; "none": none; or its checkpoint directory.
    student: str | None = None


@dataclass
class _Window:
    """Tensor state of one window being denoised."""

    request: WindowRequest
    distilled: bool  # run by the student (one pass per entry) rather than the prior (two)
    run: SessionOptions  # what the sampling arithmetic runs (the student's: deterministic DDIM on its entries)
    schedule: CosineSchedule
    generator: torch.Generator
    x: torch.Tensor  # (1, L, HAND_DIM)
    index: int  # current schedule entry
    cond: tuple | None = None  # (the condition its batch was encoded into, its row there)
    # The same window encoded without its history, where its history_weight mixes the
    # two predictions (mixes_history); None otherwise.
    cold: tuple | None = None
    started: float = field(default_factory=time.perf_counter)

    @property
    def opts(self) -> SessionOptions:
        return self.request.options


def _window_seed(seed: int, window: int) -> int:
    # Independent of batch composition: a window's noise depends on its own
    # session seed and window number only.
    h = hashlib.blake2b(f"{seed}:{window}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") & 0x7FFF_FFFF_FFFF_FFFF


def mixes_history(request: WindowRequest) -> bool:
    """Whether a window's steps mix the prediction given its history with the cold start's
    (``SessionOptions.history_weight``): a weight other than 1, and a history to weigh."""
    return request.options.history_weight != 1.0 and request.history is not None


def runs_distilled(options: SessionOptions, controls: SessionControls | None, student: Student | None) -> bool:
    """Whether a window with these options and controls runs on the student (``auto`` and
    ``distilled``: where there is one, the window has no controls (the adapters are
    trained on the prior) and its guidance is within the student's trained range)."""
    return (options.sampler in ("auto", "distilled") and student is not None and controls is None
            and student.fits(options.guidance))


class _Batch:
    """The condition rows of one denoiser call, gathered again only when its windows change."""

    def __init__(self) -> None:
        self.key: tuple[int, ...] = ()
        self.cond = None  # the student's rows
        self.call: guided_call.GuidedCall | None = None  # the prior's


class Runner:
    """Executes plans on a backend: encodes new windows, runs one denoiser call over
    all stepping windows of the prior (a null row for each window guided at s != 1:
    engine/guided_call.py) and one over those of the student (if any), advances
    each window's sampler. The sampling arithmetic is ``samplers``' (the functions
    the reference sampler is tested with); the array format is the backend's. The
    student's backend takes the prior's conditions (they share the condition
    encoder: engine/student.py)."""

    def __init__(self, backend: Backend, student: Student | None = None, student_backend: Backend | None = None) -> None:
        self.backend = backend
        self.student = student
        self.student_backend = student_backend
        self.windows: dict[int, _Window] = {}
        # One gathered batch per kind of denoiser call: (student?, cold?) -> _Batch.
        self._batches = {(d, c): _Batch() for d in (False, True) for c in (False, True)}

    def add(self, wid: int, request: WindowRequest) -> int:
        """Take a new window; returns its number of denoiser calls."""
        o = request.options
        gen = torch.Generator().manual_seed(_window_seed(o.seed, request.index))
        x = torch.randn((1, WINDOW_FRAMES, HAND_DIM), generator=gen)
        distilled = runs_distilled(o, request.controls, self.student)
        if distilled:
            sched = self.student.schedule
            run = replace(o, sampler="ddim", steps=sched.num_steps, eta=0.0)
        else:
            run = o if o.sampler in ("ddim", "ddpm") else replace(o, sampler="ddim")
            sched = samplers.schedule_for(run.steps)
        self.windows[wid] = _Window(request, distilled, run, sched, gen, x, sched.num_steps - 1)
        return sched.num_steps

    def _encode(self, wids: list[int]) -> None:
        reqs = [self.windows[w].request for w in wids]
        blank = np.zeros((HISTORY_FRAMES, HAND_STATE_JOINTS, ROT6D), np.float32)  # ignored: has_history is False
        body = np.stack([r.body for r in reqs])
        hist = np.stack([blank if r.history is None else r.history for r in reqs])
        cond = self.backend.encode(body, hist, np.array([r.history is not None for r in reqs]))
        for k, w in enumerate(wids):
            self.windows[w].cond = (cond, k)
        mixed = [k for k, r in enumerate(reqs) if mixes_history(r)]
        if mixed:  # the same bodies once more, as cold starts
            n = len(mixed)
            cold = self.backend.encode(body[mixed], np.zeros((n, *blank.shape), np.float32), np.zeros(n, bool))
            for row, k in enumerate(mixed):
                self.windows[wids[k]].cold = (cold, row)

    def _prior_x0(self, wids: list[int], ws: list[_Window], x: torch.Tensor, t: torch.Tensor,
                  cold: bool = False) -> torch.Tensor:
        b = self._batches[False, cold]
        key = tuple(wids)
        if key != b.key:  # the batch changed: gather its condition (and control) rows once
            b.call = guided_call.plan(self.backend, [w.cold if cold else w.cond for w in ws],
                                      [w.request.controls for w in ws], [w.opts.guidance for w in ws])
            b.key = key
        return b.call.denoise(self.backend, x, t)

    def _student_x0(self, wids: list[int], ws: list[_Window], x: torch.Tensor, t: torch.Tensor,
                    cold: bool = False) -> torch.Tensor:
        b = self._batches[True, cold]
        key = tuple(wids)
        if key != b.key:
            b.cond = self.backend.batch([w.cold if cold else w.cond for w in ws], nulls=0)
            b.key = key
        x0 = self.student_backend.denoise(x, t, b.cond, guidance=torch.tensor([w.opts.guidance for w in ws]))
        return smooth_over_frames(x0)  # the distilled error is white over frames (engine/student.py)

    def execute(self, plan: Plan) -> dict[int, np.ndarray]:
        """One denoiser call for the prior's windows of ``plan`` and one for the student's;
        returns the finished windows' hand states, (L, 32, 6) each."""
        if plan.start:
            self._encode(plan.start)
        finished: dict[int, np.ndarray] = {}
        for distilled in (False, True):
            wids = [w for w in plan.step if self.windows[w].distilled == distilled]
            if wids:
                finished.update(self._step(wids, distilled))
        return finished

    def _step(self, wids: list[int], distilled: bool) -> dict[int, np.ndarray]:
        ws = [self.windows[w] for w in wids]
        x = torch.cat([w.x for w in ws])
        t = torch.stack([w.schedule.timesteps[w.index] for w in ws])
        x0_of = self._student_x0 if distilled else self._prior_x0
        x0 = x0_of(wids, ws, x, t, cold=False)
        mixed = [k for k, w in enumerate(ws) if w.cold is not None]
        if mixed:  # c + w (h - c), per window (SessionOptions.history_weight)
            sel = torch.tensor(mixed)
            c = x0_of([wids[k] for k in mixed], [ws[k] for k in mixed], x.index_select(0, sel), t.index_select(0, sel),
                      cold=True)
            weight = torch.tensor([ws[k].opts.history_weight for k in mixed]).view(-1, 1, 1)
            x0 = x0.index_copy(0, sel, c + weight * (x0.index_select(0, sel) - c))
        finished: dict[int, np.ndarray] = {}
        # One vectorised sampler update per group of windows sharing a sampler;
        # noise still comes from each window's own generator.
        groups: dict[tuple, list[int]] = {}
        for k, w in enumerate(ws):
            groups.setdefault((w.run.sampler, w.run.steps, w.run.eta), []).append(k)
        for rows in groups.values():
            opts, sched = ws[rows[0]].run, ws[rows[0]].schedule
            idx = torch.tensor([ws[k].index for k in rows])
            noise = torch.cat([samplers.noise_for(opts, ws[k].index, tuple(ws[k].x.shape), ws[k].generator) for k in rows])
            sel = torch.tensor(rows)
            new_x = samplers.step(opts, sched, x.index_select(0, sel), idx, x0.index_select(0, sel), noise)
            for n, k in enumerate(rows):
                w = ws[k]
                w.x = new_x[n : n + 1]
                w.index -= 1
                if w.index < 0:
                    finished[wids[k]] = w.x[0].reshape(WINDOW_FRAMES, HAND_STATE_JOINTS, ROT6D).numpy()
        return finished

    def remove(self, wid: int) -> None:
        self.windows.pop(wid, None)


def make_backend(loaded: LoadedModel, config: EngineConfig, name: str = "model") -> Backend:
    """The backend ``config`` asks for, over the loaded model (threads set, device picked)."""
    device = pick_device(config.device)
    if device.type == "cpu":
        set_cpu_threads(config.threads)
    backend = config.backend
    if backend == "auto":
        # Measured (benchmarks/throughput.py, README): on CPU torch beats ONNX
        # Runtime at every batch size this engine uses (764 vs 634 frames/s for
        # one stream, 1311 vs 1205 for 16), and CUDA is torch's anyway.
        backend = "torch"
    if backend == "onnx":
        if device.type != "cpu":
            raise ValueError("the ONNX backend runs on the CPU; use backend 'torch' for CUDA")
        onnx_dir = config.onnx_dir or str(cache_root() / "onnx" / loaded.meta.get("checksum", name)[:16])
        return OnnxBackend(loaded.model, onnx_dir, threads=config.threads)
    if backend == "torch":
        return TorchBackend(loaded.model, device, dtype=precision.resolve(config.precision, device),
                            compile=config.compile, checksum=loaded.meta.get("checksum"), model_dir=loaded.directory)
    raise ValueError(f"backend must be auto, torch or onnx, got {backend!r}")


class BatchEngine:
    """The loop over any :class:`~handprior_runtime.engine.backends.Backend`:
    windows in (:meth:`submit`, or through sessions), hand states out to each
    window's ``on_done``. Sessions need the model's body statistics."""

    def __init__(self, backend: Backend, config: EngineConfig = EngineConfig(), body_stats: dict | None = None,
                 model_info: dict | None = None, student: Student | None = None,
                 student_backend: Backend | None = None) -> None:
        self.config = config
        self.backend = backend
        self.student = student
        self.scheduler = Scheduler(SchedulerConfig(config.max_batch, config.max_wait_ms))
        self.runner = Runner(backend, student, student_backend)
        self.body_stats = body_stats
        self.model_info = dict(model_info or {}, backend=backend.name, device=str(backend.device),
                               precision=precision.name_of(getattr(backend, "dtype", torch.float32)),
                               student=None if student is None else student.describe())
        self.set_adapters(EngineControls())
        self.sessions: dict[str, StreamSession] = {}
        self._cv = threading.Condition(threading.RLock())
        self._incoming: list[WindowRequest] = []
        self._requests: dict[int, WindowRequest] = {}
        self._cancel: set[int] = set()  # windows of closed sessions, dropped at the next tick
        self._next_wid = 0
        self._thread: threading.Thread | None = None
        self._stop = False
        self._counters: dict = {"frames_in": 0, "frames_out": 0}
        self._batch_sizes: list[int] = []
        self._latencies: list[float] = []
        self.error: BaseException | None = None

    # --- sessions -------------------------------------------------------------------

    def set_adapters(self, controls: EngineControls) -> None:
        """Serve these control adapters (the backend runs them where it can)."""
        self.controls = controls
        if getattr(self.backend, "supports_controls", False):
            self.backend.attach_adapters({k: la.adapter for k, la in controls.adapters.items()})
        self.model_info["controls"] = controls.describe()

    def resolve_controls(self, controls: ControlRequest | SessionControls | None) -> SessionControls | None:
        """A request's vectors (``bad_control`` / ``control_unavailable`` otherwise); a text
        prompt's first use loads the text encoder: call it off latency-critical threads."""
        return controls if isinstance(controls, SessionControls) else self.controls.resolve(controls)

    def set_controls(self, session_id: str, controls: ControlRequest | SessionControls | None) -> ControlsAck:
        """New controls for a session from its next window on (None or an empty request: none)."""
        with self._cv:
            s = self.sessions.get(session_id)
        if s is None:
            raise SessionError("closed", f"no open session {session_id!r}")
        try:
            resolved = self.resolve_controls(controls)
        except SessionError as exc:
            raise unchanged(exc) from None
        return s.set_controls(resolved)

    def open_session(self, rig: RigSpec, options: SessionOptions, on_frames: Callable[[HandFrames], None],
                     group: str | None = None,
                     controls: ControlRequest | SessionControls | None = None) -> StreamSession:
        """A new session; ``group`` names who opened it (the server's connection), so
        the scheduler can share the batch fairly among groups. Thread-safe, and it
        builds the rig on the calling thread, never the engine's. ``controls``: its
        controls from window 0 (refused like :meth:`set_controls`, before anything opens)."""
        if self.body_stats is None:
            raise RuntimeError("this engine has no body statistics (no model): it runs windows, not sessions")
        self.check_options(options)
        resolved = self.resolve_controls(controls)
        with self._cv:
            if len(self.sessions) >= self.config.max_sessions:
                raise SessionError("too_many_sessions", f"the engine already serves {len(self.sessions)} sessions (the limit)")
        built = build_rig(rig)
        s = StreamSession(built, options, self.body_stats, self.submit, on_frames, counters=self._counters,
                          on_close=self._forget, group=group, controls=resolved)
        with self._cv:
            self.sessions[s.id] = s
        return s

    def check_options(self, options: SessionOptions) -> None:
        """``options.validate()``, and what only this engine knows: whether it has a
        student for sampler ``distilled``, and the guidance range that one was trained for."""
        options.validate()
        if options.sampler != "distilled":
            return
        if self.student is None:
            raise SessionError("bad_options", "sampler 'distilled' needs a distilled student of this model, and "
                                              "it has none; use 'auto' or 'ddim'")
        if not self.student.fits(options.guidance):
            lo, hi = self.student.guidance_range
            raise SessionError("bad_options", f"sampler 'distilled' was trained for guidance in [{lo:g}, {hi:g}], "
                                              f"got {options.guidance!r}; use 'ddim' for others ('auto' does)")

    def close_session(self, session_id: str) -> None:
        with self._cv:
            s = self.sessions.get(session_id)
        if s is not None:
            s.close()

    def _forget(self, session_id: str) -> None:
        """A closed session leaves at once: its windows, waiting or running, are dropped
        (the loop applies it before its next schedule), not computed for nobody."""
        with self._cv:
            self.sessions.pop(session_id, None)
            kept = [r for r in self._incoming if r.session != session_id]
            self._counters["windows_cancelled"] = self._counters.get("windows_cancelled", 0) + len(self._incoming) - len(kept)
            self._incoming = kept
            self._cancel.update(w for w, r in self._requests.items() if r.session == session_id)

    def submit(self, req: WindowRequest) -> None:
        """Queue one window; the loop calls ``req.on_done(req, hands)`` when it is denoised."""
        with self._cv:
            self._incoming.append(req)
            self._cv.notify()

    # --- the loop --------------------------------------------------------------------

    def _admit(self) -> None:
        for req in self._incoming:
            wid = self._next_wid
            self._next_wid += 1
            self._requests[wid] = req
            self.scheduler.submit(wid, self.runner.add(wid, req), group=req.group)
        self._incoming.clear()

    def _drop_cancelled(self) -> None:
        for wid in self._cancel:
            if self._requests.pop(wid, None) is not None:
                self._counters["windows_cancelled"] = self._counters.get("windows_cancelled", 0) + 1
            self.runner.remove(wid)
        self.scheduler.cancel(self._cancel)
        self._cancel.clear()

    def tick(self) -> bool:
        """One schedule/execute/update round; False if there was nothing to do."""
        with self._cv:
            self._admit()
            if self._cancel:
                self._drop_cancelled()
            plan = self.scheduler.schedule()
        if not plan:
            return False
        out = self.runner.execute(plan)
        with self._cv:
            done = self.scheduler.update(plan)
            self._batch_sizes.append(len(plan.step))
        for wid in done:
            req = self._requests.pop(wid)
            w = self.runner.windows[wid]
            self._latencies.append(time.perf_counter() - w.started)
            self.runner.remove(wid)
            req.on_done(req, out[wid])
        return True

    def run_until_idle(self) -> None:
        """Inline loop (no thread) until no window is waiting or running."""
        while True:
            if not self.tick():
                with self._cv:
                    if not self._incoming and self.scheduler.queue_depth == 0 and self.scheduler.running == 0:
                        return
                    wait = self.scheduler.next_deadline()
                if wait:
                    time.sleep(min(wait, 0.01))

    def _loop(self) -> None:
        try:
            while True:
                worked = self.tick()
                if worked:
                    continue
                with self._cv:
                    if self._stop and not self._incoming and self.scheduler.running == 0 and self.scheduler.queue_depth == 0:
                        return
                    if not self._incoming:
                        wait = self.scheduler.next_deadline()
                        self._cv.wait(timeout=0.05 if wait is None else max(wait, 1e-4))
        except BaseException as exc:  # surfaced by /readyz; the server refuses new work
            self.error = exc
            raise

    def start(self) -> None:
        if self._thread is None:
            for backend in self.backends():
                getattr(backend, "start", lambda: None)()  # background compiles (compile 'auto')
            self._stop = False
            self._thread = threading.Thread(target=self._loop, name="handprior-engine", daemon=True)
            self._thread.start()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def shutdown(self, flush: bool = True) -> None:
        """Flush every session's pending frames (delivered to their callbacks), then stop."""
        if flush:
            for s in list(self.sessions.values()):
                try:
                    s.flush()
                except SessionError:
                    pass
            if self._thread is None:
                self.run_until_idle()
            else:
                deadline = time.monotonic() + 30.0
                while time.monotonic() < deadline and any(not s.idle for s in self.sessions.values()):
                    time.sleep(0.005)
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        for sid in list(self.sessions):
            self.close_session(sid)
        for backend in self.backends():
            getattr(backend, "close", lambda: None)()  # a background compile still running

    def backends(self) -> list[Backend]:
        """The prior's backend and the student's (when there is one)."""
        return [b for b in (self.backend, self.runner.student_backend) if b is not None]

    def compiled(self) -> dict[str, str]:
        """Which compiled denoisers run now ("none", "aot", "torch"), per model (compile 'auto' switches later)."""
        names = ("prior", "student")
        return {n: b.compiled_now() if hasattr(b, "compiled_now") else "none"
                for n, b in zip(names, (self.backend, self.runner.student_backend)) if b is not None}

    def stats(self) -> dict:
        with self._cv:
            out = {
                "sessions": len(self.sessions),
                "queue_depth": self.scheduler.queue_depth + len(self._incoming),
                "running_windows": self.scheduler.running,
                "batch_sizes": self._batch_sizes,
                "window_latency_s": self._latencies,
                "frames_generated": self._counters.get("frames_out", 0),
                "frames_received": self._counters.get("frames_in", 0),
                "windows_replaced": self._counters.get("windows_replaced", 0),
                "windows_cancelled": self._counters.get("windows_cancelled", 0),
            }
            self._batch_sizes, self._latencies = [], []
        return out

    # --- whole clips ------------------------------------------------------------------

    def complete_clip(self, bvh_text: str, rig: str | None, options: SessionOptions, progress=None,
                      path: str = "<upload>", joint_map: dict | None = None,
                      controls: ControlRequest | SessionControls | None = None) -> str:
        """Complete the hands of a whole BVH clip; returns the BVH text of the
        clip's own skeleton with hand joints added or replaced."""
        from handprior_runtime.engine.complete import complete_bvh_text

        return complete_bvh_text(self, bvh_text, rig, options, progress=progress, path=path, joint_map=joint_map,
                                 controls=controls)


class Engine(BatchEngine):
    """The engine of a loaded checkpoint: its backend, body statistics and model card."""

    def __init__(self, loaded: LoadedModel, config: EngineConfig = EngineConfig(), name: str = "model") -> None:
        self.loaded = loaded
        body_stats = {k: np.asarray(loaded.stats[k], dtype=np.float32) for k in ("body_mean", "body_std")}
        info = {
            "name": name,
            "config": loaded.config.to_dict(),
            "parameters": sum(p.numel() for p in loaded.model.parameters()),
            "licence": loaded.meta.get("licence"),
            "attribution": loaded.meta.get("attribution"),
            "checksum": loaded.meta.get("checksum"),
        }
        backend = make_backend(loaded, config, name)
        student, student_backend = None, None
        if backend.name == "torch":  # the exported ONNX graphs hold the prior alone
            student = load_student(loaded, config.student, backend.device)
            if student is not None:
                student_backend = TorchBackend(student.loaded.model, backend.device, dtype=backend.dtype,
                                               compile=config.compile, checksum=student.loaded.meta.get("checksum"),
                                               model_dir=student.loaded.directory)
        super().__init__(backend, config, body_stats, info, student, student_backend)
        self.set_adapters(load_controls(loaded.meta["checksum"], config.adapters,
                                        getattr(self.backend, "supports_controls", False), self.backend.name))


def load_engine(model_dir: str | Path | None = None, config: EngineConfig = EngineConfig()) -> Engine:
    """The bundled model unless ``model_dir`` names a checkpoint directory."""
    directory = Path(model_dir) if model_dir else BUNDLED_MODEL
    loaded = load_checkpoint(directory)
    return Engine(loaded, config, name=directory.name)
