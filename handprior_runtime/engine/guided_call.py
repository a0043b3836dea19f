"""The rows of one denoiser call of the prior: each window's condition, and a null
row only for the windows whose guidance needs one.

Classifier-free guidance is ``x0 = x_u + s (x_cond - x_u)``; at s = 1 that is
``x_cond`` whatever the null row predicts, so a window guided at 1 (the default
body guidance, ``SessionOptions.guidance``) needs no null row, and a call of B
such windows is B rows instead of 2B. With controls (engine/control_batch.py) the
same holds for the body term: at s_body = 1, ``x0 = x_body + s_control (x_control -
x_body)``, and x_u drops out.

A backend's null rows partner the first rows of a batch (``Backend.batch``: the
arm-aware null takes those rows' forearms), so the windows that need one go
first: :func:`plan` orders them (stably: a batch whose windows all need one, or
none does, keeps its order), and :meth:`GuidedCall.denoise` returns x0 in the
batch's own order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import torch

from handprior_runtime.engine import control_batch, samplers
from handprior_runtime.engine.controls import SessionControls


def needs_null(guidance: float) -> bool:
    """Whether a window guided at ``guidance`` needs the null row (s != 1)."""
    return guidance != 1.0


@dataclass
class GuidedCall:
    """One batch composition's denoiser call: its rows, and how x0 is made from them."""

    order: torch.Tensor | None  # (B,) the windows' order in the call (None: the batch's own)
    nulls: int  # the first ``nulls`` windows (in the call's order) have a null row
    guidance: torch.Tensor  # (B,) the body guidance, in the call's order
    cond: Any  # the backend's rows: [cond B][body-only C][null nulls]
    controls: control_batch.ControlledBatch | None  # None: no window is controlled

    def denoise(self, backend, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x (B, L, D), t (B,) in the batch's order -> guided x0 (B, L, D), the same order."""
        if self.order is not None:
            x, t = x.index_select(0, self.order), t.index_select(0, self.order)
        n = self.nulls
        if self.controls is not None:
            x0 = self.controls.denoise(backend, x, t, self.cond, self.guidance, nulls=n)
        else:
            out = backend.denoise(torch.cat([x, x[:n]]), torch.cat([t, t[:n]]), self.cond)
            x0 = out[: len(x)]
            if n:
                x0 = torch.cat([samplers.combine_guidance(torch.cat([x0[:n], out[len(x):]]), self.guidance[:n]), x0[n:]])
        if self.order is None:
            return x0
        return torch.empty_like(x0).index_copy_(0, self.order, x0)


def plan(backend, conds: Sequence, controls: Sequence[SessionControls | None], guidance: Sequence[float]) -> GuidedCall:
    """The call for windows with these condition rows (``(cond, row)`` as ``Backend.batch``
    takes them), controls and body guidance, in the batch's order."""
    order = sorted(range(len(conds)), key=lambda k: not needs_null(guidance[k]))
    nulls = sum(needs_null(g) for g in guidance)
    conds, controls, guidance = ([seq[k] for k in order] for seq in (conds, controls, guidance))
    controlled = control_batch.plan(backend, controls, guidance, nulls=nulls)
    body_rows = [] if controlled is None else [conds[k] for k in controlled.body_rows]
    permuted = order != list(range(len(order)))
    return GuidedCall(torch.tensor(order) if permuted else None, nulls, torch.tensor(guidance, dtype=torch.float32),
                      backend.batch(list(conds) + body_rows, nulls=nulls), controlled)
