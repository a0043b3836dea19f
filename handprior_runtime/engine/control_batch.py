"""The control rows of one batched denoiser call, for windows with different controls.

Every due window of every session shares one denoiser call, whatever its
controls. Without any controlled window the call is the prior's ``[cond ; null]``
(B + N rows: engine/guided_call.py), untouched. With some, the call's rows are::

    [ cond, B rows ][ body-only, C rows ][ null, N rows ]

- cond: each window's condition; a controlled window's control ON, another's OFF;
- body-only: the condition again, control NULL, for the C controlled windows
  whose control guidance differs from their body guidance (where they are equal
  the body-only branch has weight 0: x = x_u + s (x_control - x_u));
- null: the null condition; control NULL for controlled windows, OFF otherwise,
  for the first N windows: those whose body guidance is not 1 (engine/guided_call.py;
  at s_body = 1 x_u drops out, and x_body stands in for it);

and each window's x0 is (model/adapters.py ``combine_guidance``)::

    x0 = x_u + s_body (x_body - x_u) + s_control (x_control - x_body)

with x_body = x_cond for windows without controls (so their s_control term is 0
and they get exactly the prior's guidance). Each row's state and vector come
only from its own window, and the network treats rows independently, so a
window's output does not depend on its batch mates' controls. The states and
vectors are bound to the adapters by the backend (``Backend.controls``) once per
batch composition, like the condition rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from handprior_runtime.engine.controls import SessionControls
from handprior_runtime.model import adapters as ad

# Per adapter kind: (states (N,) int64 OFF/NULL/ON, vectors (N, control_dim) float32) of a call's N rows.
ControlRows = dict[str, tuple[np.ndarray, np.ndarray]]


def control_rows(controls: Sequence[SessionControls | None], body_rows: Sequence[int],
                 dims: dict[str, int], nulls: int | None = None) -> ControlRows:
    """The per-kind states and vectors of the layout above (``dims``: kind -> control_dim;
    ``nulls``: N, default B)."""
    B = len(controls)
    n = B if nulls is None else nulls
    out: ControlRows = {}
    for kind, dim in dims.items():
        has = np.array([c is not None and kind in c.vectors for c in controls], dtype=bool)
        if not has.any():
            continue
        vec = np.zeros((B, dim), np.float32)
        for k in np.flatnonzero(has):
            vec[k] = controls[k].vectors[kind]
        on = np.where(has, ad.ON, ad.OFF)
        null = np.where(has, ad.NULL, ad.OFF)
        rows = np.asarray(body_rows, dtype=np.int64)
        states = np.concatenate([on, null[rows], null[:n]]).astype(np.int64)
        vectors = np.concatenate([vec, vec[rows], vec[:n]])
        out[kind] = (states, vectors)
    return out


@dataclass
class ControlledBatch:
    """The controls of one batch composition: which windows get a body-only row, their
    control guidance, and the backend's bound controls."""

    body_rows: list[int]  # positions (in the batch) of windows with a body-only branch
    control_guidance: torch.Tensor  # (B,) s_control; 0 for windows without controls
    bound: Any  # what Backend.controls returned

    def denoise(self, backend, x: torch.Tensor, t: torch.Tensor, cond: Any, body_guidance: torch.Tensor,
                nulls: int | None = None) -> torch.Tensor:
        """x (B, L, D), t (B,), cond of B + C + N rows (cond, body-only, null; N = ``nulls``,
        default B) -> guided x0 (B, L, D)."""
        B = x.shape[0]
        n = B if nulls is None else nulls
        sel = torch.tensor(self.body_rows, dtype=torch.long)
        out = backend.denoise(torch.cat([x, x.index_select(0, sel), x[:n]]),
                              torch.cat([t, t.index_select(0, sel), t[:n]]), cond, controls=self.bound)
        C = len(self.body_rows)
        x_ctl, x_body_rows, x_u_rows = out[:B], out[B : B + C], out[B + C :]
        x_body = x_ctl.index_copy(0, sel, x_body_rows) if C else x_ctl
        # Windows without a null row are guided at s_body = 1, where x_u has weight 0.
        x_u = x_u_rows if n == B else torch.cat([x_u_rows, x_body[n:]])
        return ad.combine_guidance(x_u, x_body, x_ctl, body_guidance, self.control_guidance)


def plan(backend, controls: Sequence[SessionControls | None], body_guidance: Sequence[float],
         nulls: int | None = None) -> ControlledBatch | None:
    """The controls of a batch of windows, or None when none of them is controlled (the
    call is then the prior's own, unchanged); ``nulls``: the windows with a null row, the
    first ones (default: all)."""
    if all(c is None for c in controls):
        return None
    body_rows = [k for k, c in enumerate(controls) if c is not None and c.guidance != body_guidance[k]]
    s_control = torch.tensor([0.0 if c is None else c.guidance for c in controls])
    rows = control_rows(controls, body_rows, backend.control_dims(), nulls)
    return ControlledBatch(body_rows, s_control, backend.controls(rows))
