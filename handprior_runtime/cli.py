"""The `handprior` command line. Each sub-command imports what it needs on use,
so `handprior --help` stays instant.

Errors: :func:`main` is the one place that reports them. A known error (a bad
BVH, a rig that cannot be mapped, a missing or broken checkpoint, a bad data
folder, a bad option or path: :data:`KNOWN_ERRORS`) raised by any sub-command
is printed as one line, ``handprior CMD: error: <file>: <problem>``, with exit
status 2; ``--debug`` (anywhere on the line) shows the traceback instead. Any
other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

# The project's error types for bad input, by qualified name (matched against the
# exception's class hierarchy, so reporting one imports nothing). OSError covers
# missing and unreadable files; ValueError the option and input checks that
# raise it directly.
KNOWN_ERRORS: tuple[str, ...] = (
    "handprior_runtime.core.bvh.BvhError",
    "handprior_runtime.core.retarget.RetargetError",
    "handprior_runtime.data.build.DataBuildError",
    "handprior_runtime.model.checkpoint.CheckpointError",
    "handprior_runtime.model.adapters.AdapterError",  # also AdapterPriorMismatch
    "handprior_runtime.model.adapters.ControlError",
    "handprior_runtime.model.text_encoder.TextControlUnavailable",
    "handprior_runtime.engine.errors.SessionError",
    "handprior_runtime.engine.aot.AotUnavailable",
    "handprior_runtime.eval.motion_embedding.MotionAEError",
    "handprior_client.client.HandpriorError",
    "handprior_server.workers.WorkerStartError",
    "pydantic_core._pydantic_core.ValidationError",
    "builtins.OSError",
    "builtins.ValueError",
    "builtins.FloatingPointError",  # a diverged training run
)


def _progress() -> bool:
    """Progress bars on a terminal only: piped into a log they are noise."""
    return sys.stderr.isatty()


def _data_build(args: argparse.Namespace) -> int:
    from handprior_runtime.data.build import build_dataset

    manifest = build_dataset(
        args.bvh, args.out, rig=args.rig, mirror=args.mirror, synthetic_hands=args.synthetic_hands,
        skip_bad=args.skip_bad, seed=args.seed, progress=_progress(), fist_curl=args.fist_curl,
    )
    s = manifest["split"]
    print(
        f"{manifest['clips']} clips ({manifest['hours_source']:.2f} h; {manifest['hours_total']:.2f} h with mirrors), "
        f"{manifest['frames']} frames; train {s['train']['windows']} windows, test {s['test']['windows']}; "
        f"{len(manifest['skipped'])} skipped; {manifest['build_seconds']} s -> {args.out}"
    )
    for b in manifest["skipped"]:
        print(f"  skipped {b['file']}: {b['error']}", file=sys.stderr)
    if "synthetic" in manifest["hands"]:
        print("note: " + manifest["hands_note"])
    return 0


def _data_preview(args: argparse.Namespace) -> int:
    from handprior_runtime.eval.preview import preview_clip

    input_file(args.clip)
    output_file(args.out)
    out = preview_clip(args.clip, args.out, rig=args.rig, seed=args.seed, num_frames=args.frames)
    print(f"wrote {out}")
    return 0


def _train_prior(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from handprior_runtime.dataclass_cli import given
    from handprior_runtime.model.licence import model_metadata
    from handprior_runtime.model.training import TrainConfig, load_train_config, train_prior

    if args.stop_at is not None and args.stop_at < 1:
        raise ValueError(f"--stop-at must be a step of 1 or more, got {args.stop_at}")
    flags = given(args, TrainConfig)
    saved = load_train_config(args.out) if args.resume else None
    config = replace(saved, **flags) if saved else TrainConfig(**flags)
    result = train_prior(args.data, args.out, config, resume=args.resume, overwrite=args.overwrite,
                         stop_at=args.stop_at, extra=model_metadata(args.data), progress=_progress())
    print(f"trained to step {result.step}; checkpoint {result.checkpoint}")
    return 0


def _train_flags(parser: argparse.ArgumentParser) -> None:
    from handprior_runtime.dataclass_cli import add_fields
    from handprior_runtime.model.training import TrainConfig

    add_fields(parser, TrainConfig)


def _adapter_flags(parser: argparse.ArgumentParser) -> None:
    from handprior_runtime.model.adapter_training import add_adapter_arguments

    add_adapter_arguments(parser)


def _train_adapter(args: argparse.Namespace) -> int:
    from handprior_runtime.model.adapter_training import run_adapter_command

    return run_adapter_command(args)


def _student_flags(parser: argparse.ArgumentParser) -> None:
    from handprior_runtime.model.distillation import add_student_arguments

    add_student_arguments(parser)


def _train_student(args: argparse.Namespace) -> int:
    from handprior_runtime.model.distillation import run_student_command

    return run_student_command(args)


def _engine_config(args: argparse.Namespace):
    from handprior_runtime.engine.core import EngineConfig

    return EngineConfig(device=args.device, backend=args.backend, student="none" if args.no_student else args.student,
                        compile=args.compile, precision=args.precision)


def _complete(args: argparse.Namespace) -> int:
    import time

    from handprior_runtime.engine.complete import complete_file
    from handprior_runtime.engine.core import load_engine
    from handprior_runtime.engine.session import SessionOptions

    # Everything that can be checked is checked before the model loads, not after the work.
    input_file(args.input)
    output_file(args.output)
    opts = SessionOptions(commit=args.commit, steps=args.steps, sampler=args.sampler, guidance=args.guidance, seed=args.seed,
                          history_weight=args.history_weight)
    opts.validate()
    request = _control_request(args)
    engine = load_engine(args.model, _engine_config(args))
    controls = engine.resolve_controls(request)  # a bad control fails here, before the clip is read
    t0 = time.perf_counter()
    n = complete_file(engine, args.input, args.output, args.rig, opts, progress=not args.quiet and _progress(),
                      rig_map=args.rig_map, controls=controls)
    dt = time.perf_counter() - t0
    shown = "" if controls is None else f"; controls {controls.describe()}"
    print(f"wrote {args.output}: {n} frames in {dt:.2f} s ({n / dt:.0f} frames/s, {engine.backend.name} on "
          f"{engine.backend.device}{shown})")
    return 0


def _control_request(args: argparse.Namespace):
    """The controls of ``--attribute NAME=LEVEL`` (repeated), ``--text`` and ``--control-guidance``,
    shape-checked before any model loads."""
    from handprior_runtime.engine.controls import ControlRequest, parse_attribute_flags

    request = ControlRequest(parse_attribute_flags(args.attribute or ()) or None, args.text, args.control_guidance)
    request.checked_guidance()
    if request.empty and args.control_guidance is not None:
        raise ValueError("--control-guidance needs a control: --attribute NAME=LEVEL or --text PROMPT")
    return None if request.empty else request


def _compile(args: argparse.Namespace) -> int:
    import time

    import torch

    from handprior_runtime.engine import aot, precision
    from handprior_runtime.engine.backends import set_cpu_threads
    from handprior_runtime.engine.core import BUNDLED_MODEL
    from handprior_runtime.engine.student import load_student
    from handprior_runtime.model.checkpoint import load_checkpoint

    threads = set_cpu_threads(args.threads)
    dtype = precision.resolve(args.precision, torch.device("cpu"))
    loaded = load_checkpoint(args.model or BUNDLED_MODEL)
    models = [("prior", loaded)]
    student = None if args.no_student else load_student(loaded, args.student)
    if student is not None:
        models.append(("student", student.loaded))
    for name, m in models:
        for part in aot.PARTS:
            t0 = time.perf_counter()
            compiled = aot.ensure(m.model.to(dtype), m.meta["checksum"], part)
            print(f"{name} {part}: {compiled.path} ({time.perf_counter() - t0:.0f} s, {threads} threads, "
                  f"{precision.name_of(dtype)})")
    return 0


def _export_onnx(args: argparse.Namespace) -> int:
    from handprior_runtime.engine.backends import export_onnx
    from handprior_runtime.engine.core import BUNDLED_MODEL
    from handprior_runtime.model.checkpoint import load_checkpoint

    loaded = load_checkpoint(args.model or BUNDLED_MODEL)
    enc, den = export_onnx(loaded.model, args.out)
    print(f"wrote {enc} and {den} (dynamic batch; inputs and outputs are named as in docs/onnx.md)")
    return 0


def input_file(path: str | Path) -> Path:
    """``path`` if it is a readable file; otherwise an OSError naming it (checked before any work)."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder, expected a file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    return path


def output_file(path: str | Path) -> Path:
    """``path`` if a file can be written there; otherwise an OSError naming it, so
    that a long computation never ends in a failed write."""
    path = Path(path)
    parent = path.parent
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder, expected a file name to write")
    if not parent.is_dir():
        raise FileNotFoundError(f"{path}: cannot write it, the folder {parent} does not exist")
    return path


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line, and whose flags can be
    added only once its sub-command is chosen (:meth:`defer`): building the whole
    command tree then imports no torch, so ``handprior --help`` stays instant."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._deferred: list = []

    def defer(self, add_flags) -> None:
        self._deferred.append(add_flags)

    def parse_known_args(self, args=None, namespace=None):
        while self._deferred:
            self._deferred.pop(0)(self)
        return super().parse_known_args(args, namespace)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _leaf_parsers(parser: argparse.ArgumentParser):
    """Every parser of the command tree that has no sub-commands of its own."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield parser
    for action in subs:
        for child in dict.fromkeys(action.choices.values()):  # aliases map to one parser
            yield from _leaf_parsers(child)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="handprior", description="Hand motion completion for full-body motion.")
    p.add_argument("--debug", action="store_true", help="show the Python traceback of an error")
    sub = p.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="build training data, preview clips").add_subparsers(dest="data_cmd", required=True)
    b = data.add_parser("build", help="BVH folders -> training arrays")
    b.add_argument("--bvh", nargs="+", required=True, metavar="DIR", help="folders (searched recursively) or files")
    b.add_argument("--out", required=True, help="output directory")
    b.add_argument("--rig", default="auto", help="rig preset (bandai, mixamo, smplx), a JSON map, or auto")
    b.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=True, help="add left-right mirrored copies")
    b.add_argument("--synthetic-hands", action="store_true", help="generate procedural hands (for rigs without fingers)")
    b.add_argument("--skip-bad", action="store_true", help="skip unreadable files and report them instead of stopping")
    from handprior_runtime.data.anatomy import CAPTURED_FIST_CURL, FIST_CURL

    b.add_argument("--fist-curl", type=float, default=FIST_CURL, metavar="C",
                   help="the tightest curl the synthetic hands' poses hold, in (0.3, 1]: 1 the joints' limits "
                        f"(default, the bundled model's data), {CAPTURED_FIST_CURL} where captured fists are")
    b.add_argument("--seed", type=int, default=0)
    b.set_defaults(func=_data_build)

    pv = data.add_parser("preview", help="draw a clip's skeleton with hands to a PNG")
    pv.add_argument("clip", help="a BVH file")
    pv.add_argument("--out", required=True, help="output .png")
    pv.add_argument("--rig", default="auto")
    pv.add_argument("--frames", type=int, default=6)
    pv.add_argument("--seed", type=int, default=0)
    pv.set_defaults(func=_data_preview)

    train = sub.add_parser("train", help="train models").add_subparsers(dest="train_cmd", required=True)
    tp = train.add_parser("prior", help="train the body-hand prior (also under torchrun)")
    tp.add_argument("--data", required=True, help="a directory written by `handprior data build`")
    tp.add_argument("--out", required=True, help="run directory (checkpoints, loss curve, log)")
    tp.defer(_train_flags)  # one flag per TrainConfig field, with its default and help
    tp.add_argument("--resume", action="store_true",
                    help="continue the run in --out with its saved train_config.json (flags given here change it)")
    tp.add_argument("--overwrite", action="store_true", help="start over in an --out that holds a run")
    tp.add_argument("--stop-at", type=int, default=None, metavar="STEP",
                    help="stop after this step as if interrupted, the learning-rate schedule still that of "
                         "--steps (a time-boxed run; --resume continues it)")
    tp.set_defaults(func=_train_prior)
    # `handprior train adapter` (model/adapter_training.py register_adapter), its flags deferred
    # until it is chosen: building them imports torch.
    ta = train.add_parser("adapter", help="train a control adapter (attribute or text) on a frozen prior")
    ta.defer(_adapter_flags)
    ta.set_defaults(func=_train_adapter)
    ts = train.add_parser("student", help="distil a prior into a few-step student (the guidance scale as an input)")
    ts.defer(_student_flags)
    ts.set_defaults(func=_train_student)

    def engine_args(q):
        q.add_argument("--model", default=None, help="checkpoint directory (default: the bundled model)")
        q.add_argument("--device", default="auto", help="auto, cpu, cuda")
        q.add_argument("--backend", default="auto", help="auto, torch, onnx")
        st = q.add_mutually_exclusive_group()
        st.add_argument("--student", default=None, metavar="DIR",
                        help="distilled student of the model for sampler 'distilled' / 'auto' "
                             "(default: the bundled one where it fits the model)")
        st.add_argument("--no-student", action="store_true", help="no distilled student ('auto' runs the model's own sampler)")
        q.add_argument("--compile", choices=("none", "cached", "aot", "torch"), default="cached",
                       help="compiled denoisers: 'cached' (default) uses those `handprior compile` built for this "
                            "CPU, 'aot' builds missing ones first, 'none' runs eager torch")
        precision_arg(q)

    def precision_arg(q):
        import os

        from handprior_runtime.engine.precision import PRECISIONS

        # The environment's choice, as the server's (HANDPRIOR_PRECISION), else auto.
        q.add_argument("--precision", choices=PRECISIONS, default=os.environ.get("HANDPRIOR_PRECISION", "auto"),
                       help="what the denoiser computes in: 'auto' (default) is bfloat16 on a CPU with native bf16 "
                            "(AVX512-BF16, AMX; the denoiser about 2x float32's), else float32")

    c = sub.add_parser("complete", help="complete the hands of a whole BVH clip")
    c.add_argument("input", help="input BVH")
    c.add_argument("-o", "--output", required=True, help="output BVH (the input's skeleton with hands)")
    c.add_argument("--rig", default="auto", help="rig preset: bandai, mixamo, smplx, auto")
    c.add_argument("--rig-map", default=None, help="JSON file mapping template joints to the rig's joints")
    from handprior_runtime.engine import controls as C  # torch-free, like the options
    from handprior_runtime.engine import options as O  # the one source of the options' defaults (torch-free)

    c.add_argument("--steps", type=int, default=O.DEFAULTS.steps, help=O.describe("steps"))
    c.add_argument("--sampler", default=O.DEFAULTS.sampler, choices=O.SAMPLERS)
    c.add_argument("--guidance", type=float, default=O.DEFAULTS.guidance, help=O.describe("guidance"))
    c.add_argument("--history-weight", type=float, default=O.DEFAULTS.history_weight, metavar="W",
                   help=O.describe("history_weight"))
    c.add_argument("--commit", type=int, default=O.BATCH_COMMIT,
                   help=f"frames kept per window, in [1, {O.BATCH_COMMIT}] (default: the paper's whole windows)")
    c.add_argument("--seed", type=int, default=O.DEFAULTS.seed)
    c.add_argument("--attribute", action="append", metavar="NAME=LEVEL",
                   help="an attribute control, level in [0, 1], repeatable: fist, spread (both hands) or "
                        "fist_left, spread_right, ... (one hand); e.g. --attribute fist=0.8 --attribute spread=0.2")
    c.add_argument("--text", default=None, metavar="PROMPT",
                   help="a text control, e.g. \"waving with an open hand\" (needs the text extra: "
                        "pip install 'handprior[text]')")
    c.add_argument("--control-guidance", type=float, default=None, metavar="X",
                   help=f"guidance scale of the controls, separate from --guidance, in "
                        f"[{C.CONTROL_GUIDANCE_RANGE[0]:g}, {C.CONTROL_GUIDANCE_RANGE[1]:g}] "
                        f"(default {C.DEFAULT_CONTROL_GUIDANCE['attribute']:g}, with --text "
                        f"{C.DEFAULT_CONTROL_GUIDANCE['text']:g})")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    engine_args(c)
    c.set_defaults(func=_complete)

    co = sub.add_parser("compile", help="build the compiled denoisers of a model and its student for this CPU",
                        description="Compiles the denoisers ahead of time (AOTInductor, needs a C++ compiler) into "
                                    "the cache (HANDPRIOR_CACHE_DIR, default ~/.cache/handprior), where `serve` and "
                                    "`complete` find them. About a minute per denoiser on two cores; once per "
                                    "model, torch version, CPU and thread count.")
    co.add_argument("--model", default=None, help="checkpoint directory (default: the bundled model)")
    co.add_argument("--student", default=None, metavar="DIR", help="its distilled student (default: the bundled one "
                                                                 "where it fits the model)")
    co.add_argument("--no-student", action="store_true", help="the model's denoiser only")
    co.add_argument("--threads", type=int, default=None, help="the thread count to build for (default: cores; "
                                                               "`serve --workers N` runs each worker on cores / N)")
    precision_arg(co)
    co.set_defaults(func=_compile)

    ex = sub.add_parser("export", help="export the model").add_subparsers(dest="export_cmd", required=True)
    eo = ex.add_parser("onnx", help="ONNX graphs of the condition encoder and the denoise step")
    eo.add_argument("--out", required=True, help="output directory (encoder.onnx, denoiser.onnx)")
    eo.add_argument("--model", default=None, help="checkpoint directory (default: the bundled model)")
    eo.set_defaults(func=_export_onnx)

    for module in ("handprior_runtime.eval.evaluate", "handprior_server.cli", "handprior_client.cli",
                   "handprior_runtime.integrations.vmc"):
        try:
            register = __import__(module, fromlist=["register"]).register
        except ImportError as exc:
            if exc.name not in (module, module.split(".")[0]):
                raise  # a real missing dependency, not an absent optional part
            continue
        register(sub)
    for leaf in _leaf_parsers(p):
        # --debug after the sub-command too; SUPPRESS keeps one given before it.
        leaf.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        leaf.set_defaults(command_name=leaf.prog)
    return p


def _is_a(exc: BaseException, *qualified_names: str) -> bool:
    names = {f"{c.__module__}.{c.__qualname__}" for c in type(exc).__mro__}
    return not names.isdisjoint(qualified_names)


def is_known_error(exc: BaseException) -> bool:
    return _is_a(exc, *KNOWN_ERRORS)


def _is_rig_error(exc: BaseException) -> bool:
    """A rig that cannot be mapped: the retargeter's error, or a session's refusal of the rig."""
    return _is_a(exc, "handprior_runtime.core.retarget.RetargetError") or getattr(exc, "code", None) == "bad_rig"


def describe_error(exc: BaseException) -> str:
    """One line: the file and the problem where the error names them."""
    errors = getattr(exc, "errors", None)
    if callable(errors) and type(exc).__name__ == "ValidationError":  # pydantic: field: problem, ...
        text = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'value'}: {e['msg']}" for e in errors())
    elif isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


def _input_of(args: argparse.Namespace) -> str | None:
    """The input file of a command that reads one (its positional ``input`` or ``clip``)."""
    path = getattr(args, "input", None) or getattr(args, "clip", None)
    return str(path) if isinstance(path, (str, Path)) else None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if args.debug or not is_known_error(exc):
            raise
        text = describe_error(exc)
        source = _input_of(args)
        if source and source not in text and _is_rig_error(exc):
            text = f"{source}: {text}"  # a rig problem is the input clip's; the retargeter sees no files
        print(f"{args.command_name}: error: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
