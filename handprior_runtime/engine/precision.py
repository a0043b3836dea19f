"""The number format the denoiser and condition encoder compute in (``EngineConfig.precision``).

- ``float32``: everything in float32 (the library's default, and the reference).
- ``bfloat16``: weights and activations in bfloat16. On a CPU with native bf16 dot
  products (AVX512-BF16, AMX) its matmuls run about 4x as many FLOP/s as float32 ones
  (712 against 162 GFLOP/s at 1024 x 1024 on this project's 2-core AMD EPYC), and the
  compiled denoiser about twice as fast at 16-128 windows a call (a little slower at
  one; README, speed). The sampler's arithmetic stays float32: each call's inputs are
  cast in and its x0 cast back out. The hands differ from float32 ones by 0.08 deg on
  average (at most 0.8 deg on the captured clips).
- ``float16``: CUDA only (CPU float16 matmuls are slower, not faster).
- ``auto`` (the server's and ``handprior complete``'s default): bfloat16 on a CPU with
  native bf16, else float32. CUDA stays float32 under ``auto`` (not measured here).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch-free at import: the CLI's choices come from here
    import torch

PRECISIONS = ("auto", "float32", "bfloat16", "float16")


def dtype_of(name: str) -> "torch.dtype":
    """float32 / bfloat16 / float16 -> the torch dtype."""
    import torch

    return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[name]


def cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (AVX512-BF16 or AMX); without it
    oneDNN emulates bf16 and float32 is faster."""
    import torch

    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(torch.cpu, p, lambda: False)()) for p in probes)


def resolve(precision: str, device: "torch.device") -> "torch.dtype":
    """The dtype ``precision`` means on ``device`` (module docstring); a ValueError names a bad one."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        precision = "bfloat16" if device.type == "cpu" and cpu_has_native_bf16() else "float32"
    if precision == "float16" and device.type != "cuda":
        raise ValueError("precision float16 runs on CUDA only; on the CPU use bfloat16 or float32")
    return dtype_of(precision)


def name_of(dtype: "torch.dtype") -> str:
    """torch.bfloat16 -> "bfloat16"."""
    return str(dtype).removeprefix("torch.")
