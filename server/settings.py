"""Every setting of the service, in one object.

Values come from (highest first) explicit keyword arguments (what the CLI
passes), the environment (``HANDPRIOR_<NAME>``, e.g. ``HANDPRIOR_MAX_SESSIONS=32``)
and the defaults below. ``docs/protocol.md`` lists them for operators.
"""

from __future__ import annotations

import ipaddress
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from handprior_runtime.core.constants import DIFFUSION_STEPS
from handprior_runtime.engine.precision import PRECISIONS

LOOPBACK_NAMES = {"localhost", "ip6-localhost", "ip6-loopback"}


def is_loopback(host: str) -> bool:
    """True for hosts that only accept local connections (127.0.0.0/8, ::1, localhost)."""
    h = host.strip().strip("[]").lower()
    if h in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Configuration of ``handprior serve`` (env prefix ``HANDPRIOR_``)."""

    model_config = SettingsConfigDict(env_prefix="HANDPRIOR_", extra="ignore", frozen=True)

    # --- binding and access ---------------------------------------------------------
    host: str = Field("127.0.0.1", description="interface to bind")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0: any free port)")
    api_key: SecretStr | None = Field(
        None, description="when set, REST (except /healthz, /readyz, the schema) and the websocket require it")
    allow_public: bool = Field(
        False, description="allow binding a non-loopback host without an API key (--insecure-bind)")

    # --- model and engine -------------------------------------------------------------
    model: str | None = Field(None, description="model directory; unset: the bundled model")
    adapters: tuple[str, ...] | None = Field(
        None, description="control adapter directories (one per kind, each trained on this model); unset: the "
                          "bundled adapters that fit the model; []: no controls. Env: a JSON list")
    student: str | None = Field(
        None, description="distilled student directory (handprior train student), distilled from this model; "
                          "unset: the bundled student where it fits the model; 'none': no student")
    device: Literal["auto", "cpu", "cuda"] = "auto"
    backend: Literal["auto", "torch", "onnx"] = "auto"
    compile: Literal["none", "cached", "aot", "auto", "torch"] = Field(
        "auto", description="compiled denoisers (README, speed): 'auto' loads the ones built for this model and "
                            "CPU, and builds missing ones in a background process while serving eagerly; 'aot' "
                            "builds them before serving; 'cached' never builds; 'none': eager torch")
    precision: Literal[PRECISIONS] = Field(
        "auto", description="what the denoiser computes in (README, speed): 'auto' is bfloat16 on a CPU with "
                            "native bf16 (AVX512-BF16, AMX; the denoiser about 2x float32's), else float32; "
                            "float16 is for CUDA")
    max_batch: int = Field(64, ge=1, le=4096, description="windows per batched denoiser call")
    max_wait_ms: float = Field(2.0, ge=0, le=1000, description="how long a window waits for others to batch")
    threads: int | None = Field(None, ge=1, le=1024, description="CPU threads for the model")
    workers: int | None = Field(None, ge=1, le=64, description="server processes sharing the port, each with its "
                                "own engine and a share of the session and completion limits: on a CPU, one per "
                                "core serves many streams past the GIL of one process (README, speed). Unset: one "
                                "per core available to the server (at most 4) on a CPU, 1 on CUDA")

    # --- websocket limits -------------------------------------------------------------
    max_sessions: int = Field(64, ge=1, description="open sessions over all connections")
    max_message_bytes: int = Field(1 << 20, ge=1024, description="largest websocket message accepted")
    max_pending_frames: int = Field(900, ge=1, description="frames accepted but not yet sent back, per session")
    idle_timeout_s: float = Field(60.0, gt=0, description="a session without messages for this long is closed")
    shutdown_timeout_s: float = Field(10.0, ge=0, description="how long shutdown waits to flush sessions")
    # 4 MiB is minutes of hands for one connection's characters (a 45-frame JSON
    # hands message is about 60 kB); the total bounds what many idle readers hold.
    max_outgoing_bytes: int = Field(
        4 << 20, ge=1 << 16, description="replies (hands, pongs, errors, ...) queued for one connection and not yet "
                                         "written; a client that lets more pile up is disconnected (code 1008)")
    max_outgoing_bytes_total: int = Field(
        64 << 20, ge=1 << 16, description="replies queued over all connections; past it the connection with the most "
                                          "unread is disconnected (code 1008), so many slow readers cannot add up")

    # --- HTTP ---------------------------------------------------------------------------
    header_timeout_s: float = Field(10.0, gt=0, description="a connection must send a request's headers within "
                                                            "this long (slow-loris guard)")
    body_timeout_s: float = Field(60.0, gt=0, description="a POST body must arrive within this long (408 beyond)")

    # --- REST limits --------------------------------------------------------------------
    max_request_bytes: int = Field(32 << 20, ge=1024, description="largest POST /v1/complete body")
    max_clip_frames: int = Field(36000, ge=1, description="longest clip POST /v1/complete takes")
    max_concurrent_completions: int = Field(2, ge=1, description="REST completions run at once (others wait)")
    max_queued_completions: int = Field(4, ge=0, description="REST completions waiting for their turn; more are "
                                                             "answered 503 with Retry-After")

    # --- bounds of session options (engine.options holds their defaults) ---------------
    max_steps: int = Field(DIFFUSION_STEPS, ge=1, le=DIFFUSION_STEPS,
                           description="largest 'steps' a client may ask for (at most the trained schedule's)")

    log_level: Literal["critical", "error", "warning", "info", "debug", "trace"] = "info"

    @field_validator("host")
    @classmethod
    def _host_is_one_name(cls, v: str) -> str:
        # '127.0.0.1 ' would pass the loopback check and fail only when binding.
        if not v or v != v.strip() or any(c.isspace() for c in v):
            raise ValueError(f"the host must be an address or a name without spaces, got {v!r}")
        return v

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, v: object) -> object:
        # HANDPRIOR_API_KEY= (empty) means no key, not the empty key.
        if isinstance(v, str) and not v.strip():
            return None
        return v

    @property
    def key(self) -> str | None:
        return self.api_key.get_secret_value() if self.api_key is not None else None

    def check_bind(self) -> None:
        """Refuse a public bind without an API key unless explicitly allowed."""
        if self.key is None and not self.allow_public and not is_loopback(self.host):
            raise ValueError(
                f"refusing to listen on {self.host!r} without an API key: set HANDPRIOR_API_KEY, "
                "or pass --insecure-bind (HANDPRIOR_ALLOW_PUBLIC=1) to serve without one"
            )
