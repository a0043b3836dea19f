"""Resume state of a training run, without pickle: tensors (module weights and the
optimizer's moments) in one safetensors file, scalars (step, optimizer param
groups and counters, anything else) in a JSON file beside it, both replaced
atomically. Shared by the prior's and the adapters' training loops.

Tensor keys: ``<module>.<param>`` for each named module, ``optim.<pid>.<name>``
for the optimizer state; the JSON holds the caller's ``info`` plus
``optimizer = {"param_groups", "scalars"}``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file


def check_run_dir(out_dir: Path, state_file: Path, what: str, *, resume: bool, overwrite: bool) -> bool:
    """Whether ``out_dir`` holds a run (its resume state ``state_file``); one that
    the caller neither resumes nor overwrites is refused with FileExistsError, so
    a run is never clobbered by accident."""
    has_state = state_file.is_file()
    if has_state and not resume and not overwrite:
        raise FileExistsError(f"{out_dir} already holds {what}; pass resume=True (--resume) to continue it, "
                              "or overwrite=True (--overwrite) to start over")
    return has_state


def save_train_state(path: Path, stem: str, modules: dict[str, torch.nn.Module | None],
                     opt: torch.optim.Optimizer, info: dict) -> None:
    """Write ``path/<stem>.safetensors`` and ``path/<stem>.json`` (None modules are skipped)."""
    path.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    for name, module in modules.items():
        if module is not None:
            tensors.update({f"{name}.{k}": v.detach().cpu().contiguous() for k, v in module.state_dict().items()})
    osd = opt.state_dict()
    scalars: dict = {}
    for pid, st in osd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optim.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[k] = v
    doc = dict(info, optimizer={"param_groups": osd["param_groups"], "scalars": scalars})
    tmp_t, tmp_j = path / f".{stem}.safetensors.tmp", path / f".{stem}.json.tmp"
    save_file(tensors, str(tmp_t))
    tmp_j.write_text(json.dumps(doc, indent=1))
    os.replace(tmp_t, path / f"{stem}.safetensors")
    os.replace(tmp_j, path / f"{stem}.json")


def load_train_state(path: Path, stem: str, opt: torch.optim.Optimizer,
                     device: str | torch.device = "cpu") -> tuple[dict, dict[str, dict[str, torch.Tensor]]]:
    """Restore ``opt`` from ``path/<stem>.*``; return (the JSON document, module name ->
    its state dict) for the caller to load into its modules."""
    doc = json.loads((path / f"{stem}.json").read_text())
    tensors = load_file(str(path / f"{stem}.safetensors"), device=str(device))
    modules: dict[str, dict[str, torch.Tensor]] = {}
    state: dict = {}
    for k, v in tensors.items():
        head, rest = k.split(".", 1)
        if head == "optim":
            pid, name = rest.split(".", 1)
            state.setdefault(int(pid), {})[name] = v
        else:
            modules.setdefault(head, {})[rest] = v
    for pid, sc in doc["optimizer"]["scalars"].items():
        state.setdefault(int(pid), {}).update(sc)
    opt.load_state_dict({"state": state, "param_groups": doc["optimizer"]["param_groups"]})
    return doc, modules
