"""Content and style labels of a clip (what it shows, how it is performed).

The Bandai-Namco layout keeps them beside each clip: ``<clip>.json`` holds ids
(``{"content": 6, "style": 11}``) resolved through ``../cfg/content_label.txt``
and ``../cfg/style_label.txt`` (one ``<set>_<name>`` per line, by id). Other
clips named ``<set>_<content>_<style>_<take>`` carry them in the name. The data
build records them per clip and the synthetic hand generator uses them as
priors; previews print them.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

_NAMED = re.compile(r"^[^_]+_(?P<content>[^_]+)_(?P<style>[^_]+)_\d+$")


def clip_labels(path: str | Path) -> tuple[str | None, str | None]:
    """(content, style) of the clip at ``path``: from its sidecar JSON and the
    cfg label lists, else from its file name, else (None, None)."""
    path = Path(path)
    sidecar = path.with_suffix(".json")
    cfg = path.parent.parent / "cfg"
    if sidecar.is_file() and cfg.is_dir():
        try:
            ids = json.loads(sidecar.read_text())
            content = (cfg / "content_label.txt").read_text().split()[int(ids["content"])]
            style = (cfg / "style_label.txt").read_text().split()[int(ids["style"])]
            return content.split("_", 1)[-1], style.split("_", 1)[-1]
        except (OSError, ValueError, KeyError, IndexError, TypeError, json.JSONDecodeError):
            pass  # a sidecar that does not resolve: fall back to the name
    m = _NAMED.match(path.stem)
    return (m["content"], m["style"]) if m else (None, None)
