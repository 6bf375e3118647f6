"""Service settings, read from the environment (prefix ``CURRIPO_``); ``get_settings()`` is cached
and tests build their own ``Settings`` instead of touching a global."""

from __future__ import annotations

import os
import re
import secrets
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from curripo_core.config import MAX_ENSEMBLE, POOL_PROFILES
from curripo_core.queries import QueryStrategy
from curripo_core.tasks import TASKS

REWARD_ENSEMBLE = 5
"""the service's models per user: K = 5 as the issue-17 runs (docs/decisions.md, "queries that teach")."""


ADMIN_TOKEN_PATTERN = r"^[!-~]{8,512}$"
"""an admin token: 8-512 visible ASCII characters. A header carries nothing else as the client wrote it (a CR from an
env file's line end, a space, a non-ASCII letter: the token would be accepted here and never match a request)."""


class UnusableSettings(ValueError):
    """A setting read from a file of the service's (not the environment's, which pydantic checks) that it cannot
    use; what the commands say in words, without a traceback."""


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
    admin_token: str | None = Field(
        default=None,
        description="admin bearer token, 8-512 visible ASCII characters (generated on first start if unset)",
    )
    host: str = Field(default="127.0.0.1", min_length=1, max_length=253, description="the address serve listens on")
    port: int = Field(default=8000, ge=1, le=65535, description="the port serve listens on")
    max_batch: int = Field(
        default=1024, ge=1, le=1 << 20, description="largest preference or observation batch one request may carry"
    )
    policy_cache: int = Field(default=64, ge=1, le=4096, description="loaded policies kept in the serving LRU")
    label_link_days: float = Field(default=7.0, gt=0, le=3650, description="how long a labelling link can be opened")
    label_instruction: str | None = Field(
        default=None,
        min_length=1,
        max_length=200,
        pattern=r"^[^\x00-\x1f\x7f]*$",
        description="what the label page asks a person to judge (default: the task's own words)",
    )
    label_session_days: float = Field(
        default=30.0, gt=0, le=3650, description="how long a browser's labelling session lasts"
    )
    public_url: str | None = Field(
        default=None, min_length=1, max_length=500, description="base URL for labelling links (default: the request's)"
    )
    max_body_bytes: int = Field(
        default=4 << 20,
        ge=1024,
        le=1 << 30,
        description="largest request body; larger ones answer 413 from Content-Length, or while streaming",
    )
    metrics_public: bool = Field(default=False, description="serve /metrics without the admin token")
    heartbeat_s: float = Field(default=2.0, ge=0.05, le=60, description="how often a running job heartbeats")
    stale_s: float = Field(
        default=20.0, ge=0.2, le=3600, description="a running job without a heartbeat this long is re-queued"
    )
    job_stall_s: float = Field(
        default=3600.0,
        ge=1.0,
        le=86400,
        description="a training, traversal or pool build job reporting no progress this long is taken for hung: "
        "given back (failed after 3 attempts), and its worker process restarts",
    )
    worker_restart_s: float = Field(
        default=1.0, ge=0.05, le=60, description="serve restarts a dead worker after this, doubling per quick death"
    )
    worker_restart_max_s: float = Field(default=30.0, ge=0.05, le=600, description="the longest restart backoff")
    health_refresh_s: float = Field(
        default=0.5, ge=0.02, le=1.0, description="how often /health's state is refreshed in the background"
    )
    query_strategy: QueryStrategy = Field(
        default="active",
        description="how a person's next pair is chosen: active (a fixed first set, then the pairs the person's "
        "ensemble disagrees on most) or uniform (at random); GET /users/{id}/queries/next?strategy= overrides it",
    )
    compute: Literal["ray", "local"] = Field(
        default="ray",
        description="where a traversal's stages run: ray (as Ray tasks: on the cluster at CURRIPO_RAY_ADDRESS, or on "
        "a local Ray the worker starts on its first traversal, capped at this machine's CPUs and a 100 MB object "
        "store) | local (in the worker process, one after the other)",
    )
    ray_address: str | None = Field(
        default=None,
        min_length=1,
        max_length=500,
        description="the Ray cluster a worker joins (ray.init's address: auto, host:6379, ray://host:10001); unset: "
        "the local Ray",
    )
    reward_ensemble: int = Field(
        default=REWARD_ENSEMBLE,
        ge=1,
        le=MAX_ENSEMBLE,
        description="reward models trained per user (an ensemble: active queries read their disagreement)",
    )

    @field_validator("ray_address", mode="before")
    @classmethod
    def _ray_address(cls, v: object) -> object:
        return None if isinstance(v, str) and not v.strip() else v  # CURRIPO_RAY_ADDRESS= (empty): the local Ray

    @field_validator("task")
    @classmethod
    def _task(cls, v: str) -> str:
        if v not in TASKS:
            raise ValueError(f"CURRIPO_TASK must be one of {', '.join(TASKS)}, got {v!r}")
        return v

    @field_validator("admin_token")
    @classmethod
    def _usable_token(cls, v: str | None) -> str | None:
        if v is not None and not re.fullmatch(ADMIN_TOKEN_PATTERN, v):
            raise ValueError(
                f"the admin token must be 8-512 visible ASCII characters, no spaces (this one has {len(v)} "
                "characters): a CR from an env file's line end, a space or a non-ASCII letter never reaches the "
                "service as written, so no request could match it"
            )
        return v

    @field_validator("pool_profile")
    @classmethod
    def _profile(cls, v: str) -> str:
        if v not in POOL_PROFILES:
            raise ValueError(f"CURRIPO_POOL_PROFILE must be one of {', '.join(POOL_PROFILES)}, got {v!r}")
        return v

    @model_validator(mode="after")
    def _timing(self) -> Settings:
        if self.stale_s < 2 * self.heartbeat_s:
            raise ValueError(
                f"CURRIPO_STALE_S ({self.stale_s}) must be at least twice CURRIPO_HEARTBEAT_S ({self.heartbeat_s}): "
                "a job must miss a heartbeat before it is taken for dead"
            )
        if self.worker_restart_max_s < self.worker_restart_s:
            raise ValueError("CURRIPO_WORKER_RESTART_MAX_S must be at least CURRIPO_WORKER_RESTART_S")
        return self

    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'curripo.db').resolve()}"

    @property
    def artifacts(self) -> Path:
        return self.artifact_dir or self.data_dir / "artifacts"

    def traversal_dir(self, tid: int) -> Path:
        """Traversal ``tid``'s directory: its state, checkpoints and stored probe segments."""
        return self.artifacts / "traversals" / f"t{tid}"

    def keep_private(self) -> None:
        """For a process of the service (``serve``, ``worker``): what it creates is its owner's alone
        (umask 077: files 0600, folders 0700; the database holds every token hash and label, the
        artifacts every policy), and a SQLite database left readable by an earlier version is
        tightened to 0600. Files made before by hand elsewhere are left as they are."""
        from .db import sqlite_file

        os.umask(0o077)
        db = sqlite_file(self.db_url)
        for p in () if db is None else (Path(f"{db}{s}") for s in ("", "-wal", "-shm")):
            if p.exists():
                p.chmod(0o600)

    def stored_admin_token(self) -> str | None:
        """The configured admin token, else the one in data_dir/admin_token, else None (nothing is made);
        UnusableSettings when that file holds none a request could carry."""
        if self.admin_token:
            return self.admin_token
        path = self.data_dir / "admin_token"
        if not path.exists():
            return None
        token = path.read_text(errors="replace").strip()
        if not re.fullmatch(ADMIN_TOKEN_PATTERN, token):  # "" or a character no header carries: no admin
            raise UnusableSettings(
                f"{path} holds no usable admin token (it must be 8-512 visible ASCII characters, no spaces; it has "
                f"{len(token)} characters): write one there, or remove the file and a new one is made"
            )
        return token

    def ensure_admin_token(self) -> tuple[str, bool]:
        """The admin token: the configured one, else the one in data_dir/admin_token (mode 0600), else a new
        one written there. Returns (token, created_now)."""
        found = self.stored_admin_token()
        if found is not None:
            return found, False
        path = self.data_dir / "admin_token"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        token = secrets.token_urlsafe(32)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(token + "\n")
        return token, True


@lru_cache
def get_settings() -> Settings:
    return Settings()
