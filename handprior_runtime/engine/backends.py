"""Where the denoiser runs. A backend is three calls (whisper's ``Inference``)::

    cond = backend.encode(body, history, has_history)     # once per new window (a batch of them)
    cond = backend.batch([(cond, row), ...], nulls=n)      # the rows of one denoiser call
    x0   = backend.denoise(x_t, t, cond)                   # once per diffusion step

A condition is opaque to the engine: it only passes what ``encode`` returned
back to ``batch`` with a row number, so it never learns the array format (a
``Condition`` of torch tensors, or a dict of numpy arrays for ONNX Runtime).
``batch`` appends ``nulls`` rows of the null (unconditional) condition for the
guidance branch. ``denoise`` takes and returns float32 CPU tensors.

``TorchBackend`` runs the PyTorch module (CPU threads set, CUDA, and bfloat16 or
float16 where asked: engine/precision.py); ``OnnxBackend`` runs the two exported graphs
(condition encoder, denoise step) in ONNX Runtime.

Control adapters (engine/control_batch.py) add two calls, where a backend runs them::

    bound = backend.controls(rows)                         # per-row control states + vectors, per batch
    x0    = backend.denoise(x_t, t, cond, controls=bound)  # the adapters' residuals added

``supports_controls`` says whether it does: the exported ONNX graphs hold the
prior alone, so controls need the torch backend.
"""

from __future__ import annotations

import copy
import logging
import os
import threading
import warnings
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np
import torch

from handprior_runtime.engine import aot
from handprior_runtime.model.network import CONDITION_BATCH_AXIS, Condition, ConditionEncoder, DenoiseStep, HandPrior

Rows = Sequence[tuple[Any, int]]  # (a condition from encode, one of its rows), in batch order


class Backend(Protocol):
    name: str
    device: torch.device

    def encode(self, body: np.ndarray, history: np.ndarray, has_history: np.ndarray) -> Any:
        """body (B, L, 22, 12), history (B, P, 32, 6), has_history (B,) bool -> a condition of B rows."""

    def batch(self, rows: Rows, nulls: int) -> Any:
        """The given rows, in order, then ``nulls`` rows of the null condition."""

    def denoise(self, x_t: torch.Tensor, t: torch.Tensor, cond: Any, controls: Any = None) -> torch.Tensor:
        """x_t (N, L, 192) float32, t (N,) model steps, cond of N rows -> x0_hat (N, L, 192) float32 on the CPU.
        ``controls``: what :meth:`controls` returned for these N rows (backends with adapters only)."""

    # Optional (backends that run control adapters; see the module docstring):
    # supports_controls: bool
    # def control_dims(self) -> dict[str, int]: adapter kind -> control vector length
    # def controls(self, rows: ControlRows) -> Any: bound per-row controls for denoise


def runs(rows: Rows) -> list[tuple[Any, list[int]]]:
    """Consecutive rows of the same condition grouped, order kept: one gather per group."""
    out: list[tuple[Any, list[int]]] = []
    for cond, k in rows:
        if out and out[-1][0] is cond:
            out[-1][1].append(k)
        else:
            out.append((cond, [k]))
    return out


def pick_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but no CUDA GPU is available")
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be auto, cpu or cuda, got {device!r}")
    return torch.device(device)


def set_cpu_threads(threads: int | None = None) -> int:
    """Intra-op threads = physical cores by default: on small CPUs extra
    threads only contend (measured on 2 cores: 2 threads beat 4)."""
    n = threads or max(1, min(os.cpu_count() or 1, 8))
    torch.set_num_threads(n)
    return n


class TorchBackend:
    name = "torch"
    supports_controls = True

    def __init__(self, model: HandPrior, device: torch.device, dtype: torch.dtype = torch.float32,
                 compile: str = "none", checksum: str | None = None, model_dir: Path | None = None) -> None:
        """``dtype``: what the model computes in (engine/precision.py); ``compile``: one of
        engine/aot.py's modes; ``checksum`` / ``model_dir``: the checkpoint's, which key a
        compiled package and let a background process build one."""
        self.device, self.dtype = device, dtype
        self.model = model.to(device).eval()
        if dtype != torch.float32:  # a copy: the loaded checkpoint stays float32 for other engines
            self.model = copy.deepcopy(self.model).to(dtype)
        # Calls with control hooks stay eager (a hook is a Python callable per batch).
        self._switch_lock = threading.Lock()
        self._denoise, self._encode, self._building, self.compiled = aot.compiled_for(
            self.model, compile, checksum, model_dir, device, self.dtype)
        self._null: Condition | None = None
        self.adapters: dict = {}  # adapter kind -> ControlAdapter on this device (attach_adapters)

    def attach_adapters(self, adapters: dict) -> None:
        """kind -> :class:`~handprior_runtime.model.adapters.ControlAdapter`, moved to this device and dtype."""
        self.adapters = {k: a.to(self.device, self.dtype).eval() for k, a in adapters.items()}

    def control_dims(self) -> dict[str, int]:
        return {k: a.config.control_dim for k, a in self.adapters.items()}

    @torch.inference_mode()
    def controls(self, rows: dict):
        """Per kind (states (N,), vectors (N, D)) -> one hook over every adapter that has rows
        (an adapter's OFF rows keep the prior's tokens bit for bit)."""
        from handprior_runtime.model.adapters import ControlBatch

        hooks = [self.adapters[k].bind(ControlBatch(torch.from_numpy(v).to(self.device, self.dtype),
                                                    torch.from_numpy(s).to(self.device)))
                 for k, (s, v) in rows.items()]

        def hook(layer: int, h: torch.Tensor) -> torch.Tensor:
            for one in hooks:
                h = one(layer, h)
            return h

        return hook

    def _switch_when_built(self) -> None:
        """Take the package a background build (compile 'auto') has finished: from the engine
        thread between two calls, or from whoever asks which denoiser runs (an idle engine makes
        no calls). The swap is one attribute; the lock keeps two askers from loading it twice."""
        with self._switch_lock:
            building = self._building
            if building is None:
                return
            found = building.ready()
            if found is False:
                return
            self._building = None
            if found is not None:
                self._encode = found.get("encoder", self._encode)
                self._denoise, self.compiled = found["denoiser"], "aot"

    def compiled_now(self) -> str:
        """Which denoiser runs ("none", "aot", "torch"), after taking a finished background build."""
        if self._building is not None:
            self._switch_when_built()
        return self.compiled

    def start(self) -> None:
        """The engine starts serving: a missing package's background build (compile 'auto') begins."""
        if self._building is not None:
            self._building.start()

    def close(self) -> None:
        """Stop a background build that is still running."""
        if self._building is not None:
            self._building.cancel()
            self._building = None

    @torch.inference_mode()
    def encode(self, body: np.ndarray, history: np.ndarray, has_history: np.ndarray) -> Condition:
        b = torch.from_numpy(np.ascontiguousarray(body)).to(self.device, self.dtype)
        h = torch.from_numpy(np.ascontiguousarray(history.reshape(len(history), history.shape[1], -1))).to(self.device, self.dtype)
        keep_h = torch.from_numpy(np.asarray(has_history, dtype=bool)).to(self.device)
        if self._building is not None:
            self._switch_when_built()
        return self._encode(b, h, keep_history=keep_h)

    @torch.inference_mode()
    def _null_rows(self, n: int) -> Condition:
        if self._null is None:
            self._null = self.model.null_condition(1, device=self.device)
            self._null = Condition(*(x.to(self.dtype) for x in self._null))
        return self._null.repeat(n)

    @torch.inference_mode()
    def batch(self, rows: Rows, nulls: int) -> Condition:
        # A whole encoded batch in its own order is taken as it is: a one-pass student's
        # windows start and finish in the same tick, so that is every tick of a stream.
        parts = [c if ks == list(range(c.batch_size)) else c.index_select(torch.tensor(ks, device=self.device))
                 for c, ks in runs(rows)]
        if nulls:
            null = self._null_rows(nulls)
            if self.model.config.arm_aware_null:
                # The null rows partner the first ``nulls`` rows: they take those rows' forearms.
                null = null.with_wrist_basis(torch.cat([p.wrist_basis for p in parts])[:nulls])
            if self.model.config.null_history:  # ... and their histories
                null = null._replace(history_tokens=torch.cat([p.history_tokens for p in parts])[:nulls])
            parts.append(null)
        return parts[0] if len(parts) == 1 else Condition.cat(parts or [self._null_rows(0)])

    @torch.inference_mode()
    def denoise(self, x_t: torch.Tensor, t: torch.Tensor, cond: Condition, controls=None,
                guidance: torch.Tensor | None = None) -> torch.Tensor:
        """``guidance`` (N,): the scales of a distilled student's rows (its input; None for a prior)."""
        g = None if guidance is None else guidance.to(self.device, torch.float32)
        if self._building is not None:
            self._switch_when_built()
        fn = self.model.denoise if controls is not None else self._denoise
        return fn(x_t.to(self.device, self.dtype), t.to(self.device), cond, adapter=controls, guidance=g).float().cpu()


# --- ONNX -------------------------------------------------------------------------------

ENCODER_INPUTS = ("body", "history", "cond_mask", "history_mask")
COND_OUTPUTS = Condition._fields
COND_BATCH_AXIS = CONDITION_BATCH_AXIS


def export_onnx(model: HandPrior, out_dir: str | Path, opset: int = 18) -> tuple[Path, Path]:
    """Export the condition encoder and the denoise step with a dynamic batch.
    ``out_dir`` is a directory (-> ``encoder.onnx``, ``denoiser.onnx``) or a
    ``NAME.onnx`` path for the denoiser (the encoder goes to ``NAME.encoder.onnx``).
    Returns the two file paths."""
    out = Path(out_dir)
    if out.suffix == ".onnx":
        enc_path, den_path = out.with_suffix(".encoder.onnx"), out
        out = out.parent
    else:
        enc_path, den_path = out / "encoder.onnx", out / "denoiser.onnx"
    out.mkdir(parents=True, exist_ok=True)
    model = model.eval().float()
    cfg = model.config
    B = 2
    body = torch.randn(B, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim)
    hist = torch.randn(B, cfg.history_frames, cfg.hand_dim)
    mask = torch.ones(B, dtype=torch.bool)
    batch = torch.export.Dim("batch", min=1, max=4096)
    cond = model.encode_condition(body, hist)
    x = torch.randn(B, cfg.window_frames, cfg.hand_dim)
    t = torch.tensor([3, 40])
    onnx_log = logging.getLogger("torch.onnx")
    level = onnx_log.level
    onnx_log.setLevel(logging.ERROR)  # "torchvision is not installed" lines are noise here
    with torch.no_grad(), warnings.catch_warnings():
        # torch.export's own deprecation chatter; our code raises none.
        warnings.simplefilter("ignore")
        # Two distinct mask tensors: torch.export merges an input passed twice,
        # which would tie history_mask to cond_mask in the graph.
        torch.onnx.export(
            ConditionEncoder(model), (body, hist, mask, mask.clone()), str(enc_path), input_names=list(ENCODER_INPUTS),
            output_names=list(COND_OUTPUTS), dynamic_shapes=({0: batch},) * 4, opset_version=opset, dynamo=True,
            verbose=False,
        )
        torch.onnx.export(
            DenoiseStep(model), (x, t, *cond), str(den_path), input_names=["x_t", "t", *COND_OUTPUTS],
            output_names=["x0_hat"], dynamic_shapes=({0: batch}, {0: batch}, *({COND_BATCH_AXIS[k]: batch} for k in COND_OUTPUTS)),
            opset_version=opset, dynamo=True, verbose=False,
        )
    onnx_log.setLevel(level)
    return enc_path, den_path


class OnnxBackend:
    """ONNX Runtime on CPU; the condition is a dict of numpy arrays."""

    name = "onnx"
    device = torch.device("cpu")
    supports_controls = False  # the exported graphs are the prior alone

    def __init__(self, model: HandPrior, export_dir: str | Path, threads: int | None = None) -> None:
        import onnxruntime as ort

        enc, den = Path(export_dir) / "encoder.onnx", Path(export_dir) / "denoiser.onnx"
        if not (enc.is_file() and den.is_file()):
            enc, den = export_onnx(model, export_dir)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads or torch.get_num_threads()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.encoder = ort.InferenceSession(str(enc), opts, providers=["CPUExecutionProvider"])
        self.denoiser = ort.InferenceSession(str(den), opts, providers=["CPUExecutionProvider"])
        cfg = model.config
        self._shape = (cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim, cfg.history_frames, cfg.hand_dim)
        self._null: dict | None = None
        self._arm_aware_null = cfg.arm_aware_null
        self._null_history = cfg.null_history

    def _run_encoder(self, body, history, cond_mask, history_mask) -> dict[str, np.ndarray]:
        outs = self.encoder.run(None, {"body": body.astype(np.float32), "history": history.astype(np.float32),
                                       "cond_mask": cond_mask, "history_mask": history_mask})
        return dict(zip(COND_OUTPUTS, outs))

    def encode(self, body: np.ndarray, history: np.ndarray, has_history: np.ndarray) -> dict:
        B = len(body)
        return self._run_encoder(body, history.reshape(B, history.shape[1], -1), np.ones(B, dtype=bool),
                                 np.asarray(has_history, dtype=bool))

    def _null_rows(self, n: int) -> dict:
        if self._null is None:
            L, J, F, P, D = self._shape
            self._null = self._run_encoder(np.zeros((1, L, J, F), np.float32), np.zeros((1, P, D), np.float32),
                                           np.zeros(1, dtype=bool), np.zeros(1, dtype=bool))
        return {k: np.repeat(v, n, axis=COND_BATCH_AXIS[k]) for k, v in self._null.items()}

    def batch(self, rows: Rows, nulls: int) -> dict:
        parts = [{k: np.take(v, ks, axis=COND_BATCH_AXIS[k]) for k, v in c.items()} for c, ks in runs(rows)]
        null = self._null_rows(nulls)
        if nulls and self._arm_aware_null:
            # The null rows partner the first ``nulls`` rows: they take those rows' forearms.
            null["wrist_basis"] = np.concatenate([p["wrist_basis"] for p in parts])[:nulls]
        if nulls and self._null_history:  # ... and their histories
            null["history_tokens"] = np.concatenate([p["history_tokens"] for p in parts], axis=COND_BATCH_AXIS["history_tokens"])[:nulls]
        parts.append(null)
        return {k: np.concatenate([p[k] for p in parts], axis=COND_BATCH_AXIS[k]) for k in COND_OUTPUTS}

    def control_dims(self) -> dict[str, int]:
        return {}

    def controls(self, rows: dict):
        from handprior_runtime.engine.controls import control_unavailable

        raise control_unavailable("controls need the torch backend; the ONNX graphs hold the prior alone")

    def denoise(self, x_t: torch.Tensor, t: torch.Tensor, cond: dict, controls=None) -> torch.Tensor:
        if controls is not None:
            self.controls({})
        feeds = {"x_t": x_t.detach().cpu().numpy().astype(np.float32), "t": t.cpu().numpy().astype(np.int64), **cond}
        return torch.from_numpy(self.denoiser.run(None, feeds)[0])
