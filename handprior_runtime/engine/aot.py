"""Denoisers compiled ahead of time (AOTInductor): built once per model and CPU, loaded in milliseconds.

Eager torch runs a denoiser call as about 150 separate ops, and at the batch sizes
of streaming most of them are elementwise work (the KCCA's five softmaxes and their
gate weights, the norms with their AdaLN, GELU, the gated residuals) that reads and
writes whole tensors between the GEMMs. Inductor fuses that work into C++ loops
around the GEMMs; torch.compile does the same, but traces and compiles in every new
process (about 90 s on two cores), where an AOTInductor package is a shared library
that a later process loads in 10 ms. Measured in README, "Speed".

Each model has two packages (``PARTS``): its denoise step, run every step, and its
condition encoder, run once per window (the body tokens and every block's KCCA keys
and values; after the denoiser, the largest cost of a streamed frame). A package
holds the weights and code of one part for one CPU, so its cache key is the weights'
checksum, the part, the network's source, the torch version, the CPU's vector ISA and
the thread count it was built for (inductor fixes its loops' thread count at build
time). The packages live in ``aot/`` of the engine's cache (engine/cache.py).

Modes (``EngineConfig.compile``, ``handprior serve --compile``):

- ``none``: eager torch.
- ``cached``: a package already built for this model and CPU, else eager (never builds).
- ``aot``: build what is missing now (15-55 s per package on two cores), then use it.
- ``auto``: ``cached``, and a model whose denoiser package is missing has both built by
  a background process at low priority while the engine serves eagerly; the engine
  switches to them when they are ready.
- ``torch``: ``torch.compile`` in this process.

A bfloat16 model (engine/precision.py) has packages of its own. Calls with control
adapters stay eager (their hooks are Python callables per batch), as do float16 and CUDA.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Callable, NamedTuple

import torch

from handprior_runtime.engine import precision
from handprior_runtime.engine.cache import cache_root
from handprior_runtime.model import network
from handprior_runtime.model.network import (CONDITION_BATCH_AXIS, Condition, ConditionEncoder, DenoiseStep,
                                             GuidedDenoiseStep, HandPrior)

log = logging.getLogger("handprior.aot")

COMPILE_MODES = ("none", "cached", "aot", "auto", "torch")
MAX_BATCH = 1 << 14  # rows a package accepts: the engine calls with at most 2 x max_batch (<= 4096)


class AotUnavailable(RuntimeError):
    """A denoiser cannot be compiled here (no C++ compiler, not a CPU float32 / bfloat16 model) or its build failed."""


def cache_dir() -> Path:
    return cache_root() / "aot"


def compiler() -> str | None:
    """The C++ compiler inductor will use (``$CXX``, else c++ / g++ / clang++ on PATH), or None."""
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


PARTS = ("denoiser", "encoder")  # the denoise step (every step) and the condition encoder (every window)


def package_path(checksum: str, guided: bool, threads: int | None = None, part: str = "denoiser",
                 dtype: torch.dtype = torch.float32) -> Path:
    """Where the package of ``part`` of these weights (``checksum``) in ``dtype`` for this machine lives."""
    h = hashlib.sha256()
    fields = (checksum, "guided" if guided else "prior", part, str(MAX_BATCH), torch.__version__, platform.machine(),
              torch.backends.cpu.get_cpu_capability(), str(threads or torch.get_num_threads()))
    if dtype != torch.float32:  # float32 keys stay as they were: packages already built still load
        fields += (str(dtype),)
    for field in fields:
        h.update(field.encode() + b"\0")
    h.update(Path(network.__file__).read_bytes())  # the graph is traced from this code
    suffix = ("" if part == "denoiser" else f"-{part}") + ("" if dtype == torch.float32 else f"-{precision.name_of(dtype)}")
    return cache_dir() / f"{'student' if guided else 'prior'}{suffix}-{h.hexdigest()[:24]}.pt2"


def _dtype(model: HandPrior) -> torch.dtype:
    return model.in_proj.weight.dtype


def _example_inputs(model: HandPrior, batch: int = 2) -> tuple:
    cfg, dt = model.config, _dtype(model)
    body = torch.zeros(batch, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim, dtype=dt)
    cond = model.encode_condition(body, torch.zeros(batch, cfg.history_frames, cfg.hand_dim, dtype=dt))
    x = torch.zeros(batch, cfg.window_frames, cfg.hand_dim, dtype=dt)
    t = torch.full((batch,), 10, dtype=torch.long)
    head = (x, t, torch.full((batch,), 1.5)) if cfg.guidance_input else (x, t)
    return head, tuple(cond)


def _encoder_inputs(model: HandPrior, batch: int = 2) -> tuple:
    cfg, dt = model.config, _dtype(model)
    return (torch.zeros(batch, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim, dtype=dt),
            torch.zeros(batch, cfg.history_frames, cfg.hand_dim, dtype=dt), torch.ones(batch, dtype=torch.bool),
            torch.ones(batch, dtype=torch.bool))


def build(model: HandPrior, path: Path, part: str = "denoiser") -> Path:
    """Export ``part`` of ``model`` with a dynamic batch and compile it into the package ``path``
    (written whole, then renamed, so a reader never sees half a file). :func:`ensure` checks
    for a compiler first."""
    model = model.eval()
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    if part == "encoder":
        inputs = _encoder_inputs(model)
        shapes = [{0: batch}] * len(inputs)
        wrapper = ConditionEncoder(model).eval()
    else:
        with torch.no_grad():
            head, cond = _example_inputs(model)
        inputs = (*head, *cond)
        shapes = [{0: batch}] * len(head) + [{CONDITION_BATCH_AXIS[k]: batch} for k in Condition._fields]
        wrapper = (GuidedDenoiseStep if model.config.guidance_input else DenoiseStep)(model).eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".partial-{os.getpid()}-{path.name}")  # inductor wants the .pt2 suffix
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch.export's and inductor's own chatter; our code raises none
            exported = torch.export.export(wrapper, inputs, dynamic_shapes=shapes)
            torch._inductor.aoti_compile_and_package(exported, package_path=str(partial))
        os.replace(partial, path)
    except Exception as exc:  # inductor raises many kinds; the caller decides whether eager is fine
        first = (str(exc).splitlines() or [""])[0][:300]
        raise AotUnavailable(f"compiling the denoiser failed: {type(exc).__name__}: {first}") from exc
    finally:
        partial.unlink(missing_ok=True)
    return path


class CompiledDenoiser:
    """A loaded package with :meth:`HandPrior.denoise`'s call signature (no adapter hooks)."""

    def __init__(self, path: Path, guided: bool) -> None:
        self.path, self.guided = path, guided
        self._run = torch._inductor.aoti_load_package(str(path))

    def __call__(self, x_t: torch.Tensor, t: torch.Tensor, cond: Condition, adapter=None,
                 guidance: torch.Tensor | None = None) -> torch.Tensor:
        if adapter is not None:
            raise ValueError("a compiled denoiser runs without control hooks; controlled calls run eagerly")
        # The package's kernels assume the strides it was traced with: dense row-major inputs.
        head = (x_t, t.long(), guidance) if self.guided else (x_t, t.long())
        return self._run(*(a.contiguous() for a in (*head, *cond)))


class CompiledEncoder:
    """A loaded encoder package with :meth:`HandPrior.encode_condition`'s call signature."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._run = torch._inductor.aoti_load_package(str(path))

    def __call__(self, body: torch.Tensor, history: torch.Tensor, keep: torch.Tensor | None = None,
                 keep_history: torch.Tensor | None = None) -> Condition:
        B = body.shape[0]
        keep = torch.ones(B, dtype=torch.bool) if keep is None else keep.bool()
        keep_history = keep if keep_history is None else keep_history.bool()
        history = history.reshape(B, history.shape[1], -1)
        return Condition(*self._run(*(a.contiguous() for a in (body, history, keep, keep_history))))


def load(path: Path, guided: bool, part: str = "denoiser") -> CompiledDenoiser | CompiledEncoder | None:
    """The package at ``path``, or None if there is none or it does not load (a stale or broken
    file is removed so that it is built again)."""
    if not path.is_file():
        return None
    try:
        return CompiledEncoder(path) if part == "encoder" else CompiledDenoiser(path, guided)
    except Exception as exc:
        log.warning("the compiled package %s does not load (%s: %s); removing it, running eagerly", path,
                    type(exc).__name__, exc)
        path.unlink(missing_ok=True)
        return None


@contextlib.contextmanager
def _build_lock(path: Path):
    """One build per package across processes (the workers of one server start together)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def ensure(model: HandPrior, checksum: str, part: str = "denoiser") -> CompiledDenoiser | CompiledEncoder:
    """The package of ``part`` of ``model`` for this machine, built first if it is missing."""
    guided = model.config.guidance_input
    path = package_path(checksum, guided, part=part, dtype=_dtype(model))
    with _build_lock(path):
        found = load(path, guided, part)
        if found is not None:
            return found
        if compiler() is None:  # said before the build is announced
            raise AotUnavailable("no C++ compiler on PATH (install g++ or set CXX) to compile the denoiser")
        t0 = time.perf_counter()
        log.warning("compiling the %s %s for this CPU, once (about a minute on two cores) -> %s",
                    "student's" if guided else "prior's", part, path)
        build(model, path, part)
        log.warning("compiled in %.0f s", time.perf_counter() - t0)
    found = load(path, guided, part)
    if found is None:
        raise AotUnavailable(f"{path}: built but does not load")
    return found


class BackgroundBuild:
    """A low-priority process building a model's missing packages, both parts (mode ``auto``),
    started with the engine (:meth:`start`: an engine that fails to start leaves nothing
    running); :meth:`ready` polls it."""

    def __init__(self, model_dir: Path, checksum: str, guided: bool, threads: int,
                 dtype: torch.dtype = torch.float32) -> None:
        self.paths = {part: package_path(checksum, guided, threads, part, dtype) for part in PARTS}
        self.guided = guided
        self.command = [sys.executable, "-m", "handprior_runtime.engine.aot", str(model_dir), "--threads",
                        str(threads), "--checksum", checksum, "--precision", precision.name_of(dtype)]
        self.log_path = self.paths["denoiser"].with_suffix(".log")
        self.process: subprocess.Popen | None = None
        self.failed = False

    def start(self) -> None:
        if self.process is not None or self.failed:
            return
        log.warning("the %s denoiser is not compiled for this CPU yet: serving eagerly while a background process "
                    "builds it (about a minute on two cores) -> %s", "student's" if self.guided else "prior's",
                    self.paths["denoiser"])
        try:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            # Its output goes to a file, not a pipe that nobody reads while it builds.
            with open(self.log_path, "wb") as out:
                self.process = subprocess.Popen(self.command, stdin=subprocess.DEVNULL, stdout=out,
                                                stderr=subprocess.STDOUT, preexec_fn=lambda: os.nice(10))
        except OSError as exc:  # a read-only cache, no room for a process: serve eagerly, as without a compiler
            log.warning("cannot build the compiled denoiser in the background (%s); staying eager", exc)
            self.failed = True

    def ready(self) -> dict | None | bool:
        """False until started and while building; then {part: loaded package} of the parts that
        load (the denoiser among them), or None if the build failed."""
        if self.failed:
            return None
        if self.process is None or self.process.poll() is None:
            return False
        if self.process.returncode != 0:
            lines = self.log_path.read_text(errors="replace").strip().splitlines() if self.log_path.is_file() else []
            log.warning("background compile of %s failed (%s; log %s); staying eager", self.paths["denoiser"],
                        lines[-1] if lines else f"exit {self.process.returncode}", self.log_path)
            return None
        found = {part: load(path, self.guided, part) for part, path in self.paths.items()}
        found = {part: f for part, f in found.items() if f is not None}
        if "denoiser" not in found:
            return None
        log.info("switched to the compiled packages %s", ", ".join(str(f.path) for f in found.values()))
        return found

    def cancel(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


class Compiled(NamedTuple):
    """What a backend runs for one model: its denoise and encode callables, a background build
    still to come (or None) and the denoiser's mode in effect ("none", "aot", "torch")."""

    denoise: Callable
    encode: Callable
    building: BackgroundBuild | None
    mode: str


def compiled_for(model: HandPrior, mode: str, checksum: str | None, model_dir: Path | None,
                 device: torch.device, dtype: torch.dtype) -> Compiled:
    """The denoiser and condition encoder that ``mode`` gives ``model`` here (module docstring)."""
    if mode not in COMPILE_MODES:
        raise ValueError(f"compile must be one of {', '.join(COMPILE_MODES)}, got {mode!r}")
    eager = Compiled(model.denoise, model.encode_condition, None, "none")
    if mode == "none":
        return eager
    if mode == "torch":
        return eager._replace(denoise=torch.compile(model.denoise, dynamic=True), mode="torch")
    if device.type != "cpu" or dtype not in (torch.float32, torch.bfloat16) or checksum is None:
        if mode == "aot":
            raise AotUnavailable("compile 'aot' is for float32 or bfloat16 models on the CPU with a checksum "
                                 f"(here: {device.type}, {dtype})")
        return eager
    if mode == "aot":
        return Compiled(ensure(model, checksum), ensure(model, checksum, "encoder"), None, "aot")
    guided = model.config.guidance_input
    denoiser, encoder = (load(package_path(checksum, guided, part=part, dtype=dtype), guided, part) for part in PARTS)
    found = eager._replace(encode=encoder or model.encode_condition)
    if denoiser is not None:
        return found._replace(denoise=denoiser, mode="aot")
    if mode == "auto" and model_dir is not None and compiler() is not None:
        return found._replace(building=BackgroundBuild(model_dir, checksum, guided, torch.get_num_threads(), dtype))
    return found


def main(argv: list[str] | None = None) -> int:
    """The background build: ``python -m handprior_runtime.engine.aot MODEL_DIR --threads N``."""
    from handprior_runtime.model.checkpoint import load_checkpoint

    ap = argparse.ArgumentParser(description="compile a checkpoint's denoiser into the package cache")
    ap.add_argument("model", help="checkpoint directory (a prior or a distilled student)")
    ap.add_argument("--threads", type=int, required=True, help="the thread count the package is for")
    ap.add_argument("--checksum", default=None, help="refuse a checkpoint whose weights are not these")
    ap.add_argument("--precision", choices=("float32", "bfloat16"), default="float32")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    loaded = load_checkpoint(args.model)
    if args.checksum and loaded.meta["checksum"] != args.checksum:
        print(f"{args.model}: its weights changed since the engine loaded them", file=sys.stderr)
        return 1
    model = loaded.model.to(precision.dtype_of(args.precision))
    try:
        for part in PARTS:  # the denoiser first: the larger share of a streamed frame
            ensure(model, loaded.meta["checksum"], part)
    except AotUnavailable as exc:
        print(str(exc), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
