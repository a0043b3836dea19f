"""Build the installable add-on: ``python clients/blender/build_zip.py [--out DIR]``
writes DIR/handprior_blender-VERSION.zip (default clients/blender/dist/), which
Blender installs with Edit > Preferences > Add-ons > Install from Disk."""

from __future__ import annotations

import argparse
import ast
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PACKAGE = HERE / "handprior_blender"


def version() -> str:
    tree = ast.parse((PACKAGE / "__init__.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", None) == "bl_info":
            return ".".join(str(v) for v in ast.literal_eval(node.value)["version"])
    raise SystemExit("bl_info not found in handprior_blender/__init__.py")


def build(out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"handprior_blender-{version()}.zip"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted([*PACKAGE.glob("*.py"), PACKAGE / "options.json"]):
            z.write(f, f"handprior_blender/{f.name}")
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=HERE / "dist", help="output folder")
    print(build(p.parse_args().out))


if __name__ == "__main__":
    main()
