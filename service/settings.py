"""The one settings object: every knob is an environment variable ``CRASHCAST_*``."""

from __future__ import annotations

from pathlib import Path

from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CRASHCAST_", extra="ignore")

    redis_url: str | None = None
    data_dir: Path = Path("crashcast-data")
    api_keys: str = ""
    log_level: str = "info"

    # --- service: Redis layer, API, webhooks (issue 4) ---
    redis_prefix: str = "cc"
    state_stream_maxlen: int = 3000  # per camera, ~2 min at 25 fps
    alert_stream_maxlen: int = 10000  # per camera
    global_alert_stream_maxlen: int = 100000  # all cameras (fan-in stream)
    latest_ttl_s: float = 30.0  # latest state / danger map / frame JPEG expire after this
    status_stale_s: float = 10.0  # a camera whose status is older than this is reported offline
    api_max_body_bytes: int = 1_000_000
    cors_origins: str = ""  # comma-separated origins; "*" allows any
    ws_heartbeat_s: float = 15.0
    ws_queue_max: int = 1000  # a WebSocket client further behind than this is disconnected (it resumes)
    webhook_allowlist: str = ""  # comma-separated IPs, CIDRs or host names allowed despite being private
    webhook_dispatcher: bool = True  # run the webhook dispatcher inside the API process
    webhook_timeout_s: float = 5.0
    webhook_retry_base_s: float = 1.0
    webhook_retry_max_s: float = 300.0
    webhook_max_attempts: int = 12


def get_settings() -> Settings:
    return Settings()
