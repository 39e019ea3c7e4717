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


def get_settings() -> Settings:
    return Settings()
