"""Service settings: one pydantic-settings class, environment prefix ``SUCTION_GRASP_``.

Every limit of the HTTP layer lives here with its documented default. The class is
validated once at start-up (``suction-grasp serve`` builds it from the environment and
the command line) and constructed explicitly in tests, never read from a global.

List settings accept either a JSON list or a comma-separated string from the
environment, e.g. ``SUCTION_GRASP_API_KEYS=key-one,key-two``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

ENV_PREFIX = "SUCTION_GRASP_"

#: Default largest request body, bytes (a 4096x4096 uint16 PNG is at most ~32 MiB).
DEFAULT_MAX_BODY_BYTES = 32 * 1024 * 1024
#: Default largest depth image, pixels (checked from the header before decoding).
DEFAULT_MAX_IMAGE_PIXELS = 4096 * 4096
#: Default number of inferences that run at once (one per core on a 2-core box).
DEFAULT_MAX_INFLIGHT = 2
#: Default number of requests that may wait for an inference slot.
DEFAULT_MAX_QUEUE = 4
#: Default per-request deadline, seconds, from arrival to response.
DEFAULT_REQUEST_TIMEOUT_S = 10.0
#: Default ``Retry-After`` of 503 answers, seconds.
DEFAULT_RETRY_AFTER_S = 1
#: Default time uvicorn gives in-flight requests to finish on shutdown, seconds.
DEFAULT_GRACEFUL_SHUTDOWN_S = 30.0
#: Shortest API key accepted: shorter keys are guessable.
MIN_API_KEY_LENGTH = 16
#: Default data directory (embedded database, recorded frames), relative to the
#: working directory of the process.
DEFAULT_DATA_DIR = Path("data/suction-grasp")
#: File name of the embedded database inside the data directory.
DATABASE_FILE = "suction-grasp.sqlite3"
#: Default cap on the recorded frames on disk, bytes (about 3,000 640x480 frames).
DEFAULT_FRAMES_MAX_BYTES = 2 * 1024**3
#: Default time a frame is held in memory waiting for a failure report (``failures``).
DEFAULT_FRAME_HOLD_S = 300.0
#: Default memory for frames held in ``failures`` mode, bytes (about 100 640x480 frames).
DEFAULT_FRAME_HOLD_BYTES = 128 * 1024**2
#: Default answers waiting for the background writer before new ones are dropped.
DEFAULT_RECORD_QUEUE = 1000
#: Default time a database statement waits for a lock or a connection, seconds.
DEFAULT_DATABASE_TIMEOUT_S = 5.0
#: Default number of recent outcomes behind the sliding success-rate gauge.
DEFAULT_FEEDBACK_WINDOW = 100


def _split_csv(value: object) -> object:
    """Let list settings come from the environment as ``a,b,c`` as well as JSON."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            return json.loads(text)
        return [item.strip() for item in text.split(",") if item.strip()]
    return value


class Settings(BaseSettings):
    """Configuration of one service process.

    Construct it explicitly (``Settings(max_inflight=1)``) or from the environment
    (``SUCTION_GRASP_MAX_INFLIGHT=1``). Invalid combinations fail here, at start-up,
    not on the first request.
    """

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, extra="forbid", frozen=True, protected_namespaces=()
    )

    # -- network
    host: str = Field(default="127.0.0.1", description="Interface to bind.")
    port: int = Field(default=8000, ge=0, le=65535, description="TCP port (0: any free port).")

    # -- models and policies
    model_dir: Path | None = Field(
        default=None,
        description="A model directory (holding a .onnx file) or a directory of them. "
        "Unset: only the analytic policy is served.",
    )
    models: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Names (sub-directories of model_dir) to load; empty: every model found.",
    )
    default_model: str | None = Field(
        default=None, description="Model answering the learned policy when a request names none."
    )
    default_policy: Literal["learned", "analytic"] | None = Field(
        default=None,
        description="Policy of requests that name none; unset: 'learned' when model_dir is "
        "set, else 'analytic'.",
    )

    # -- limits and backpressure
    max_body_bytes: int = Field(default=DEFAULT_MAX_BODY_BYTES, gt=0)
    max_image_pixels: int = Field(default=DEFAULT_MAX_IMAGE_PIXELS, gt=0)
    max_inflight: int = Field(default=DEFAULT_MAX_INFLIGHT, ge=1)
    max_queue: int = Field(default=DEFAULT_MAX_QUEUE, ge=0)
    request_timeout_s: float = Field(default=DEFAULT_REQUEST_TIMEOUT_S, gt=0.0)
    retry_after_s: int = Field(default=DEFAULT_RETRY_AFTER_S, ge=1)
    graceful_shutdown_s: float = Field(default=DEFAULT_GRACEFUL_SHUTDOWN_S, ge=0.0)

    # -- authentication
    auth_enabled: bool = Field(default=False, description="Require an API key on /v1/*.")
    api_keys: Annotated[list[SecretStr], NoDecode] = Field(default_factory=list)
    api_keys_file: Path | None = Field(
        default=None, description="File with one API key per line ('#' starts a comment)."
    )
    auth_health: bool = Field(
        default=False, description="Also require a key on /healthz, /readyz and /metrics."
    )

    # -- pick-outcome feedback: recorded answers, outcomes and frames
    data_dir: Path = Field(
        default=DEFAULT_DATA_DIR,
        description="Where the embedded SQLite database and recorded frames live; created "
        "on first start. Relative paths are relative to the working directory.",
    )
    database_url: SecretStr | None = Field(
        default=None,
        description="SQLAlchemy URL of the database, e.g. "
        "postgresql+psycopg://user:pass@host/db; unset: SQLite in data_dir.",
    )
    record_answers: bool = Field(
        default=True, description="Record every /v1/predict answer (feedback needs it)."
    )
    record_frames: Literal["off", "failures", "all"] = Field(
        default="off",
        description="Keep depth frames: never, those a failure is reported for, or all.",
    )
    frames_max_bytes: int = Field(default=DEFAULT_FRAMES_MAX_BYTES, gt=0)
    frame_hold_s: float = Field(default=DEFAULT_FRAME_HOLD_S, gt=0.0)
    frame_hold_bytes: int = Field(default=DEFAULT_FRAME_HOLD_BYTES, ge=0)
    record_queue: int = Field(default=DEFAULT_RECORD_QUEUE, ge=1)
    database_timeout_s: float = Field(default=DEFAULT_DATABASE_TIMEOUT_S, gt=0.0)
    feedback_window: int = Field(default=DEFAULT_FEEDBACK_WINDOW, ge=1)

    # -- logging
    log_format: Literal["json", "text"] = "json"
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"

    @field_validator("models", "api_keys", mode="before")
    @classmethod
    def _lists_from_csv(cls, value: object) -> object:
        return _split_csv(value)

    @field_validator("record_frames", mode="before")
    @classmethod
    def _lower_mode(cls, value: object) -> object:
        return value.lower() if isinstance(value, str) else value

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper_level(cls, value: object) -> object:
        return value.upper() if isinstance(value, str) else value

    @model_validator(mode="after")
    def _auth_has_keys(self) -> Settings:
        keys = self.resolved_api_keys()
        short = [k for k in keys if len(k) < MIN_API_KEY_LENGTH]
        if short:
            raise ValueError(f"API keys must be at least {MIN_API_KEY_LENGTH} characters long")
        if self.auth_enabled and not keys:
            raise ValueError("auth_enabled needs at least one key in api_keys or api_keys_file")
        if self.default_policy == "learned" and self.model_dir is None:
            raise ValueError("default_policy 'learned' needs model_dir")
        return self

    def resolved_api_keys(self) -> tuple[str, ...]:
        """Every configured API key: ``api_keys`` first, then the lines of ``api_keys_file``.

        Raises ``ValueError`` when the file cannot be read, so a typo in its path fails
        at start-up rather than locking every caller out.
        """
        keys = [secret.get_secret_value() for secret in self.api_keys]
        if self.api_keys_file is not None:
            try:
                text = self.api_keys_file.read_text(encoding="utf-8")
            except OSError as exc:
                raise ValueError(f"api_keys_file cannot be read: {exc.strerror}") from exc
            for line in text.splitlines():
                key = line.split("#", 1)[0].strip()
                if key:
                    keys.append(key)
        return tuple(keys)

    def resolved_database_url(self) -> str:
        """The database URL: ``database_url``, else SQLite in ``data_dir``."""
        if self.database_url is not None:
            return self.database_url.get_secret_value()
        return f"sqlite:///{(self.data_dir / DATABASE_FILE).as_posix()}"
