"""Pictures of skeletons with hands: a strip of frames and hand close-ups."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: previews are written to files, never shown
import matplotlib.pyplot as plt
import numpy as np

from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.skeleton import TEMPLATE, hand_subtree


def _project(p: np.ndarray, yaw_deg: float = 30.0) -> np.ndarray:
    """Orthographic 3/4 view: rotate about +Y, drop depth. (..., 3) -> (..., 2)."""
    a = np.radians(yaw_deg)
    x = p[..., 0] * np.cos(a) + p[..., 2] * np.sin(a)
    return np.stack([x, p[..., 1]], axis=-1)


def _draw(ax, pos: np.ndarray, parents, colors: list[str], lw: float = 1.5, yaw: float = 30.0) -> None:
    xy = _project(pos, yaw)
    for j, p in enumerate(parents):
        if p >= 0:
            ax.plot(xy[[p, j], 0], xy[[p, j], 1], color=colors[j], lw=lw, solid_capstyle="round")


def _colors(skel) -> list[str]:
    out = []
    for n in skel.names:
        finger = any(f in n for f in ("thumb", "index", "middle", "ring", "pinky"))
        side_l = n.startswith("left")
        if finger:
            out.append("#d62728" if side_l else "#1f77b4")
        else:
            out.append("#ff9896" if side_l else ("#aec7e8" if n.startswith("right") else "#555555"))
    return out


def draw_motions(
    motions: list[tuple[str, Motion]],
    out: str | Path,
    frames: list[int] | None = None,
    num_frames: int = 6,
    title: str | None = None,
) -> Path:
    """One row per motion (same frames for each): the full body, then a
    close-up of both hands. Left side red, right side blue."""
    n = min(m.num_frames for _, m in motions)
    frames = frames or list(np.linspace(0, n - 1, num_frames).astype(int))
    rows = len(motions)
    fig, axes = plt.subplots(2 * rows, len(frames), figsize=(2.2 * len(frames), 4.4 * rows), squeeze=False)
    for r, (label, m) in enumerate(motions):
        _, pos = m.fk()
        colors = _colors(m.skeleton)
        for c, f in enumerate(frames):
            ax = axes[2 * r, c]
            centre = pos[f, 0] * np.array([1, 0, 1])
            _draw(ax, pos[f] - centre, m.skeleton.parents, colors)
            ax.set_aspect("equal")
            ax.set_xlim(-90, 90)
            ax.set_ylim(-5, 200)
            ax.axis("off")
            ax.set_title(f"{label}  f{f}" if c == 0 else f"f{f}", fontsize=8)
            hx = axes[2 * r + 1, c]
            for side, shift in (("left", 14.0), ("right", -14.0)):
                # Each hand drawn wrist-relative, side by side (right | left).
                members, local_parent = hand_subtree(side, m.skeleton)
                rel = pos[f] - pos[f, members[0]]
                for j, lp in zip(members[1:], local_parent[1:]):
                    xy = _project(rel[[members[lp], j]], 30.0)
                    hx.plot(xy[:, 0] + shift, xy[:, 1], color=colors[j], lw=1.2)
            hx.set_aspect("equal")
            hx.set_xlim(-32, 32)
            hx.set_ylim(-24, 24)
            hx.axis("off")
            if c == 0:
                hx.set_title("hands (R | L)", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def preview_clip(path: str | Path, out: str | Path, rig: str | None = None, seed: int = 0, num_frames: int = 6) -> Path:
    """Draw a BVH clip on the template with its hands (synthetic where the rig has no fingers)."""
    from handprior_runtime.data.labels import clip_labels
    from handprior_runtime.core.retarget import load_motion
    from handprior_runtime.core.skeleton import FINGER_JOINTS

    motion, rt, _ = load_motion(path, rig)
    label = "captured hands"
    if any(j not in rt.mapping for j in FINGER_JOINTS):
        from handprior_runtime.data.synthetic_hands import synthesize_hands

        content, style = clip_labels(Path(path))
        motion, _ = synthesize_hands(motion, content=content, style=style, seed=seed)
        label = "captured wrists, synthetic fingers"
    assert motion.skeleton.names == TEMPLATE.names
    return draw_motions([(label, motion)], out, num_frames=num_frames, title=f"{Path(path).name} ({label})")
