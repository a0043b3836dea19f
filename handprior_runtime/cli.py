"""The `handprior` command line. Each sub-command imports what it needs on use,
so `handprior --help` stays instant."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _data_build(args: argparse.Namespace) -> int:
    from .data_build import DataBuildError, build_dataset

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
    from .preview import preview_clip

    out = preview_clip(args.clip, args.out, rig=args.rig, seed=args.seed, num_frames=args.frames)
    print(f"wrote {out}")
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
