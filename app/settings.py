"""Service settings, read from the environment (prefix ``CURRIPO_``); ``get_settings()`` is cached
and tests build their own ``Settings`` instead of touching a global."""

from __future__ import annotations

import os
import secrets
from functools import lru_cache
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from curripo_core.config import POOL_PROFILES
from curripo_core.tasks import TASKS


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CURRIPO_", extra="ignore")

    data_dir: Path = Field(default=Path("data"), description="pools, banks, the SQLite file and the admin token")
    artifact_dir: Path | None = Field(
        default=None, description="checkpoints and bank files (default data_dir/artifacts)"
    )
    database_url: str | None = Field(default=None, description="SQLAlchemy URL (default sqlite:///data_dir/curripo.db)")
    task: str = Field(default="hc-1d", description="the task this service personalises")
    pool_profile: str = Field(
        default="paper", description="behaviour pool profile: paper (shipped with the package) | tiny (tests)"
    )
    admin_token: str | None = Field(default=None, description="admin bearer token (generated on first start if unset)")
    host: str = "127.0.0.1"
    port: int = 8000
    max_batch: int = Field(default=1024, description="largest preference or observation batch one request may carry")
    policy_cache: int = Field(default=64, description="loaded policies kept in the serving LRU")
    label_link_days: float = Field(default=7.0, gt=0, description="how long a labelling link can be opened")
    label_session_days: float = Field(default=30.0, gt=0, description="how long a browser's labelling session lasts")
    public_url: str | None = Field(default=None, description="base URL for labelling links (default: the request's)")

    @field_validator("task")
    @classmethod
    def _task(cls, v: str) -> str:
        if v not in TASKS:
            raise ValueError(f"CURRIPO_TASK must be one of {', '.join(TASKS)}, got {v!r}")
        return v

    @field_validator("pool_profile")
    @classmethod
    def _profile(cls, v: str) -> str:
        if v not in POOL_PROFILES:
            raise ValueError(f"CURRIPO_POOL_PROFILE must be one of {', '.join(POOL_PROFILES)}, got {v!r}")
        return v

    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'curripo.db').resolve()}"

    @property
    def artifacts(self) -> Path:
        return self.artifact_dir or self.data_dir / "artifacts"

    def ensure_admin_token(self) -> tuple[str, bool]:
        """The admin token: the configured one, else the one in data_dir/admin_token (mode 0600), else a new
        one written there. Returns (token, created_now)."""
        if self.admin_token:
            return self.admin_token, False
        path = self.data_dir / "admin_token"
        if path.exists():
            return path.read_text().strip(), False
        self.data_dir.mkdir(parents=True, exist_ok=True)
        token = secrets.token_urlsafe(32)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(token + "\n")
        return token, True


@lru_cache
def get_settings() -> Settings:
    return Settings()
