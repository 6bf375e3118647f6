"""SQLModel tables (the schema itself lives in migrations/) and the public shapes of the API.

Families as in full-stack-fastapi-template: ``XCreate`` (request body), ``X`` (table), ``XPublic``.
Large data never goes in the database: segments are indices into the pool file, checkpoints and
banks are paths under the artifact directory.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict
from pydantic import Field as PField
from sqlalchemy import JSON, Column, DateTime, UniqueConstraint
from sqlmodel import Field, SQLModel


def utcnow() -> datetime:
    return datetime.now(UTC)


class _HasId(Protocol):
    id: int | None


def pk(row: _HasId) -> int:
    """The primary key of a row read from its table (or flushed to it); a clear error if it has none yet."""
    if row.id is None:
        raise ValueError(f"this {type(row).__name__} row has no primary key yet (it was never flushed)")
    return row.id


class User(SQLModel, table=True):
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(max_length=200)
    token_hash: str = Field(max_length=64, unique=True, index=True)
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))
    scripted: dict | None = Field(default=None, sa_column=Column(JSON(none_as_null=True), nullable=True))
    """A scripted user's ground truth {target, eta, bandwidth} (ScriptedProfile); None for a person."""


class LabelLink(SQLModel, table=True):
    """A labelling link handed to a person: its code (stored hashed) is exchanged for a session."""

    id: int | None = Field(default=None, primary_key=True)
    user_id: int = Field(foreign_key="user.id", index=True)
    code_hash: str = Field(max_length=64, unique=True, index=True)
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))
    expires_at: datetime = Field(sa_column=Column(DateTime(timezone=True), nullable=False))


class LabelSession(SQLModel, table=True):
    """A browser's session on the comparison page (the HttpOnly cookie holds its token; stored hashed)."""

    id: int | None = Field(default=None, primary_key=True)
    user_id: int = Field(foreign_key="user.id", index=True)
    token_hash: str = Field(max_length=64, unique=True, index=True)
    link_id: int = Field(foreign_key="labellink.id")
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))
    expires_at: datetime = Field(sa_column=Column(DateTime(timezone=True), nullable=False))


class Segment(SQLModel, table=True):
    __table_args__ = (UniqueConstraint("pool_key", "pool_index"),)
    id: int | None = Field(default=None, primary_key=True)
    task: str = Field(max_length=16)
    pool_key: str = Field(max_length=64, index=True)
    pool_index: int


class Query(SQLModel, table=True):
    __table_args__ = (UniqueConstraint("user_id", "seg_a", "seg_b"),)
    id: int | None = Field(default=None, primary_key=True)
    user_id: int = Field(foreign_key="user.id", index=True)
    seg_a: int = Field(foreign_key="segment.id")
    seg_b: int = Field(foreign_key="segment.id")
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))


class Preference(SQLModel, table=True):
    id: int | None = Field(default=None, primary_key=True)
    query_id: int = Field(foreign_key="query.id", unique=True)
    user_id: int = Field(foreign_key="user.id", index=True)
    choice: str = Field(max_length=8)
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))


class RewardModel(SQLModel, table=True):
    __table_args__ = (UniqueConstraint("user_id", "version"),)
    id: int | None = Field(default=None, primary_key=True)
    user_id: int = Field(foreign_key="user.id", index=True)
    version: int
    accuracy: float | None = None
    label_count: int = 0
    bank_path: str = Field(max_length=500)
    bank_index: int
    job_id: int | None = Field(default=None, foreign_key="job.id")
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))


JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")


class Job(SQLModel, table=True):
    id: int | None = Field(default=None, primary_key=True)
    kind: str = Field(max_length=32, index=True)
    status: str = Field(default="queued", max_length=16, index=True)
    progress: float = 0.0
    message: str = Field(default="", max_length=500)
    params: dict = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))
    result: dict | None = Field(default=None, sa_column=Column(JSON, nullable=True))
    error: str | None = None
    worker_id: str | None = Field(default=None, max_length=100)
    attempts: int = 0
    cancel_requested: bool = False
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))
    started_at: datetime | None = Field(default=None, sa_column=Column(DateTime(timezone=True), nullable=True))
    heartbeat_at: datetime | None = Field(default=None, sa_column=Column(DateTime(timezone=True), nullable=True))
    finished_at: datetime | None = Field(default=None, sa_column=Column(DateTime(timezone=True), nullable=True))


class Traversal(SQLModel, table=True):
    id: int | None = Field(default=None, primary_key=True)
    job_id: int = Field(foreign_key="job.id", index=True)
    status: str = Field(default="queued", max_length=16)
    params: dict = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))
    user_ids: list = Field(default_factory=list, sa_column=Column(JSON, nullable=False))
    bank_path: str | None = Field(default=None, max_length=500)
    stop_reason: str | None = Field(default=None, max_length=32)
    stage_count: int = 0
    env_steps: int = 0
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))
    finished_at: datetime | None = Field(default=None, sa_column=Column(DateTime(timezone=True), nullable=True))


class Checkpoint(SQLModel, table=True):
    __table_args__ = (UniqueConstraint("traversal_id", "wake_index"),)
    id: int | None = Field(default=None, primary_key=True)
    traversal_id: int = Field(foreign_key="traversal.id", index=True)
    wake_index: int
    parent_id: int | None = Field(default=None, foreign_key="checkpoint.id")
    user_id: int | None = Field(default=None, foreign_key="user.id")
    stage: int
    path: str = Field(max_length=500)
    sha256: str = Field(max_length=64)
    obs_dim: int
    act_dim: int
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))


class Competence(SQLModel, table=True):
    __table_args__ = (UniqueConstraint("checkpoint_id", "user_id"),)
    id: int | None = Field(default=None, primary_key=True)
    checkpoint_id: int = Field(foreign_key="checkpoint.id", index=True)
    user_id: int = Field(foreign_key="user.id", index=True)
    value: float
    g: float | None = None
    """Ground-truth satisfaction G(w, u) of a scripted user (None for a person, who has none)."""


class Assignment(SQLModel, table=True):
    user_id: int = Field(foreign_key="user.id", primary_key=True)
    checkpoint_id: int = Field(foreign_key="checkpoint.id")
    traversal_id: int = Field(foreign_key="traversal.id")
    competence: float
    updated_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))


# ====================================================================== API shapes
class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


Target = Annotated[float, PField(ge=-100, le=100, allow_inf_nan=False)]
Eta = Annotated[float, PField(gt=0, le=100, allow_inf_nan=False)]


class ScriptedProfile(Strict):
    """A scripted user's ground truth (Eq. per-step-utility): g(d) = exp(-||(d - target) / eta||^2 / bandwidth).
    ``target`` and ``eta`` have one entry per feature of the service's task."""

    target: list[Target] = PField(min_length=1, max_length=16)
    eta: list[Eta] = PField(min_length=1, max_length=16)
    bandwidth: float = PField(gt=0, le=100, allow_inf_nan=False)


class UserCreate(Strict):
    name: str = PField(min_length=1, max_length=200)
    scripted: ScriptedProfile | None = None


class UserCreated(BaseModel):
    id: int
    name: str
    token: str


class RewardModelPublic(BaseModel):
    version: int
    accuracy: float | None
    label_count: int


class PolicyRef(BaseModel):
    checkpoint_id: int
    competence: float
    traversal_id: int


class UserPublic(BaseModel):
    id: int
    name: str
    label_count: int
    reward_model: RewardModelPublic | None
    policy: PolicyRef | None
    scripted: bool = False
    """True for a scripted user (one with a ground truth), False for a person."""
    profile: ScriptedProfile | None = None
    """The scripted user's ground truth (shown to the admin only)."""


Choice = Literal["a", "b", "equal", "skip"]


class PreferenceItem(Strict):
    query_id: int = PField(ge=1)
    choice: Choice


class PreferenceBody(Strict):
    query_id: int | None = PField(default=None, ge=1)
    choice: Choice | None = None
    items: list[PreferenceItem] | None = None


class QueryPublic(BaseModel):
    query_id: int
    segments: list[int]


class SegmentPublic(BaseModel):
    id: int
    task: str
    length: int
    feature_names: list[str]
    features: list[list[float]]
    qpos: list[list[float]]


class JobPublic(BaseModel):
    id: int
    kind: str
    status: str
    progress: float
    message: str
    error: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    result: dict[str, Any] | None = None
