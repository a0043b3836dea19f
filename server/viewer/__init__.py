"""The browser viewer `handprior serve` offers at ``/viewer``: static files only
(static/), with three.js vendored by build.mjs from the version package-lock.json
pins, so nothing is fetched from the internet at run time."""

from pathlib import Path

STATIC_DIR = Path(__file__).resolve().parent / "static"

