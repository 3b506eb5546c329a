"""Server settings, from flags and ``DRIVEPI_*`` environment variables (pydantic-settings).

A flag and its variable carry the setting's name: ``--max-batch-size`` / ``DRIVEPI_MAX_BATCH_SIZE``.
Flags win over variables, variables over defaults.

Example::

    settings = Settings.from_cli(["--port", "9000", "--device", "cpu"])
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, CliApp, SettingsConfigDict

from drivepi.clients.wire import SceneLimits


class Settings(BaseSettings):
    model_config = SettingsConfigDict(
        env_prefix="DRIVEPI_", cli_kebab_case=True, cli_prog_name="drivepi serve", cli_implicit_flags=True,
        cli_hide_none_type=True, cli_show_env_vars=True, extra="ignore",
    )

    model: str | None = Field(None, description="DrivePI checkpoint directory (default: the embedded tiny model)")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="where the model runs (auto: cuda if available)")
    dtype: Literal["auto", "float32", "bfloat16", "float16"] = Field("auto", description="weights dtype (auto: bf16 on cuda, fp32 on cpu)")
    host: str = Field("127.0.0.1", description="address to listen on")
    port: int = Field(8000, ge=0, le=65535, description="port to listen on")
    max_batch_size: int = Field(8, ge=1, le=256, description="scenes per prefill/heads batch")
    max_batch_wait_ms: float = Field(5.0, ge=0, le=1000, description="how long a prefill waits to fill its batch")
    max_running: int = Field(32, ge=1, le=1024, description="concurrent answers in the decode batch")
    max_queue: int = Field(256, ge=1, description="waiting requests per queue before answering 429")
    step_token_budget: int = Field(512, ge=1, description="tokens per decode step (running + joining questions)")
    max_concurrent_uploads: int = Field(8, ge=1, description="scene bodies decoded at once (429 above)")
    scene_cache_bytes: int = Field(1 << 30, ge=1 << 20, description="scene cache bound in bytes (LRU)")
    max_body_bytes: int = Field(64 << 20, ge=1024, description="largest request body accepted (413 above)")
    max_points: int = Field(1_500_000, ge=1, description="most LiDAR points in one scene")
    max_cameras: int = Field(12, ge=0, description="most cameras in one scene")
    max_image_pixels: int = Field(4096 * 4096, ge=1, description="most pixels in one camera image")
    max_question_chars: int = Field(4000, ge=1, description="longest question accepted")
    request_timeout_s: float = Field(60.0, gt=0, description="deadline of one request (504 after)")
    drain_timeout_s: float = Field(30.0, ge=0, description="grace period for in-flight requests on SIGTERM")
    header_timeout_s: float = Field(10.0, gt=0, le=300, description="a request's headers must arrive within this "
                                    "(from connect or the last response), else the connection is closed")
    keep_alive_timeout_s: float = Field(5.0, gt=0, le=300, description="idle keep-alive connections close after this")
    max_connections: int = Field(1000, ge=1, description="open connections at most (idle ones are closed first to make "
                                 "room); lowered to fit the file-descriptor limit")
    stall_timeout_s: float = Field(300.0, ge=0, description="/livez fails when one engine step runs longer (0: never)")
    api_key: SecretStr | None = Field(None, description="require 'Authorization: Bearer <key>' on /v1 routes")
    cors_origins: list[str] = Field(default_factory=list, description="origins allowed by CORS (off when empty)")
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="log level")
    engine_process: bool = Field(True, description="run the engine in a process of its own, beside the HTTP "
                                 "server's (off: in a thread of the server's process, sharing its GIL)")
    warmup: bool = Field(True, description="run one scene through the model before reporting ready")

    @classmethod
    def from_cli(cls, argv: list[str]) -> Settings:
        return CliApp.run(cls, cli_args=argv)

    def scene_limits(self) -> SceneLimits:
        return SceneLimits(max_points=self.max_points, max_cameras=self.max_cameras,
                           max_image_pixels=self.max_image_pixels, max_image_bytes=self.max_body_bytes)
