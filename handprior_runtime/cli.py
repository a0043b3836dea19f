"""The `handprior` command line. Each sub-command imports what it needs on use,
so `handprior --help` stays instant."""

from __future__ import annotations

import argparse
import sys


def _data_build(args: argparse.Namespace) -> int:
    from handprior_runtime.data.build import DataBuildError, build_dataset

    try:
        manifest = build_dataset(
            args.bvh, args.out, rig=args.rig, mirror=args.mirror, synthetic_hands=args.synthetic_hands,
            skip_bad=args.skip_bad, seed=args.seed,
        )
    except DataBuildError as exc:
        print(f"handprior data build: error: {exc}", file=sys.stderr)
        return 2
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

    out = preview_clip(args.clip, args.out, rig=args.rig, seed=args.seed, num_frames=args.frames)
    print(f"wrote {out}")
    return 0


def _train_prior(args: argparse.Namespace) -> int:
    from handprior_runtime.model.training import train_prior
    from handprior_runtime.model.licence import model_metadata

    result = train_prior(
        args.data, args.out, config_name=args.config, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
        seed=args.seed, resume=args.resume, val_every=args.val_every, ckpt_every=args.ckpt_every, device=args.device,
        overwrite=args.overwrite, extra=model_metadata(args.data), num_threads=args.threads,
    )
    print(f"trained to step {result.step}; checkpoint {result.checkpoint}")
    return 0


def _engine_config(args: argparse.Namespace):
    from handprior_runtime.engine.core import EngineConfig

    return EngineConfig(device=args.device, backend=args.backend)


def _complete(args: argparse.Namespace) -> int:
    import time

    from handprior_runtime.engine.complete import complete_file
    from handprior_runtime.engine.core import load_engine
    from handprior_runtime.engine.session import SessionOptions

    engine = load_engine(args.model, _engine_config(args))
    opts = SessionOptions(commit=args.commit, steps=args.steps, sampler=args.sampler, guidance=args.guidance, seed=args.seed)
    opts.validate()
    t0 = time.perf_counter()
    n = complete_file(engine, args.input, args.output, args.rig, opts, progress=not args.quiet, rig_map=args.rig_map)
    dt = time.perf_counter() - t0
    print(f"wrote {args.output}: {n} frames in {dt:.2f} s ({n / dt:.0f} frames/s, {engine.backend.name} on {engine.backend.device})")
    return 0


def _export_onnx(args: argparse.Namespace) -> int:
    from handprior_runtime.engine.backends import export_onnx
    from handprior_runtime.engine.core import BUNDLED_MODEL
    from handprior_runtime.model.checkpoint import load_checkpoint

    loaded = load_checkpoint(args.model or BUNDLED_MODEL)
    enc, den = export_onnx(loaded.model, args.out)
    print(f"wrote {enc} and {den} (dynamic batch; inputs and outputs are named as in docs/onnx.md)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="handprior", description="Hand motion completion for full-body motion.")
    sub = p.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="build training data, preview clips").add_subparsers(dest="data_cmd", required=True)
    b = data.add_parser("build", help="BVH folders -> training arrays")
    b.add_argument("--bvh", nargs="+", required=True, metavar="DIR", help="folders (searched recursively) or files")
    b.add_argument("--out", required=True, help="output directory")
    b.add_argument("--rig", default="auto", help="rig preset (bandai, mixamo, smplx), a JSON map, or auto")
    b.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=True, help="add left-right mirrored copies")
    b.add_argument("--synthetic-hands", action="store_true", help="generate procedural hands (for rigs without fingers)")
    b.add_argument("--skip-bad", action="store_true", help="skip unreadable files and report them instead of stopping")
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
    tp.add_argument("--config", default="default", help="model config: default, paper, tiny")
    tp.add_argument("--steps", type=int, default=20000)
    tp.add_argument("--batch-size", type=int, default=64)
    tp.add_argument("--lr", type=float, default=3e-4)
    tp.add_argument("--seed", type=int, default=0)
    tp.add_argument("--val-every", type=int, default=500)
    tp.add_argument("--ckpt-every", type=int, default=1000)
    tp.add_argument("--device", default="auto", help="auto, cpu, cuda")
    tp.add_argument("--threads", type=int, default=None, help="CPU threads (default: cores / processes)")
    tp.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    tp.add_argument("--overwrite", action="store_true", help="start over in an --out that holds a run")
    tp.set_defaults(func=_train_prior)

    def engine_args(q):
        q.add_argument("--model", default=None, help="checkpoint directory (default: the bundled model)")
        q.add_argument("--device", default="auto", help="auto, cpu, cuda")
        q.add_argument("--backend", default="auto", help="auto, torch, onnx")

    c = sub.add_parser("complete", help="complete the hands of a whole BVH clip")
    c.add_argument("input", help="input BVH")
    c.add_argument("-o", "--output", required=True, help="output BVH (the input's skeleton with hands)")
    c.add_argument("--rig", default="auto", help="rig preset: bandai, mixamo, smplx, auto")
    c.add_argument("--rig-map", default=None, help="JSON file mapping template joints to the rig's joints")
    c.add_argument("--steps", type=int, default=8)
    c.add_argument("--sampler", default="ddim", choices=["ddim", "ddpm"])
    c.add_argument("--guidance", type=float, default=1.5)
    c.add_argument("--commit", type=int, default=45, help="frames kept per window (45: the paper's windows)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    engine_args(c)
    c.set_defaults(func=_complete)

    ex = sub.add_parser("export", help="export the model").add_subparsers(dest="export_cmd", required=True)
    eo = ex.add_parser("onnx", help="ONNX graphs of the condition encoder and the denoise step")
    eo.add_argument("--out", required=True, help="output directory (encoder.onnx, denoiser.onnx)")
    eo.add_argument("--model", default=None, help="checkpoint directory (default: the bundled model)")
    eo.set_defaults(func=_export_onnx)

    for module in ("handprior_runtime.eval.evaluate", "handprior_server.cli", "handprior_client.cli"):
        try:
            register = __import__(module, fromlist=["register"]).register
        except ImportError as exc:
            if exc.name not in (module, module.split(".")[0]):
                raise  # a real missing dependency, not an absent optional part
            continue
        register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:
        # Bad input files and paths: one clear line, not a traceback.
        print(f"handprior {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
