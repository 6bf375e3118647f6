"""SQLModel tables (the schema itself lives in migrations/) and the public shapes of the API.

Families as in full-stack-fastapi-template: ``XCreate`` (request body), ``X`` (table), ``XPublic``.
Segments are indices into the pool file (or into a checkpoint's stored probe segments); checkpoints, banks,
probe files and built pools are keys of the artifact store (``Artifact``, ``app.store``): paths relative to the
artifact directory, which every process keeps as its own local copy of the table.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
from datetime import UTC, datetime
from enum import StrEnum
from typing import TYPE_CHECKING, Annotated, Any, Literal, Protocol, get_type_hints, overload

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, create_model, model_validator
from pydantic import Field as PField
from sqlalchemy import JSON, BigInteger, Column, DateTime, ForeignKey, Integer, LargeBinary, UniqueConstraint
from sqlmodel import Field, SQLModel

from curripo_core.traversal import CHOICES, SERVICE_TRAVERSAL_DEFAULTS, TRAVERSAL_BOUNDS, TraversalConfig


def utcnow() -> datetime:
    return datetime.now(UTC)


@overload
def as_utc(dt: datetime) -> datetime: ...
@overload
def as_utc(dt: None) -> None: ...
@overload
def as_utc(dt: datetime | None) -> datetime | None: ...
def as_utc(dt: datetime | None) -> datetime | None:
    """A stored time as an aware UTC datetime: SQLite hands back naive ones (they were written in UTC),
    PostgreSQL aware ones in the connection's time zone."""
    if dt is None:
        return None
    return dt.replace(tzinfo=UTC) if dt.tzinfo is None else dt.astimezone(UTC)


DB_INT_MAX = 2**31 - 1
"""The largest value an integer column holds on every supported database (PostgreSQL's ``integer``)."""


def _integral(v: Any) -> Any:
    """A JSON number with no fraction (``7.0``) as the int it is: JSON Schema's ``integer`` is any
    number with a zero fractional part, so a client generated from the schema may send one, and a
    strict body would refuse it. Anything else goes on to the field's own (strict) check."""
    return int(v) if type(v) is float and v.is_integer() and abs(v) <= 2**63 else v


INTEGRAL = BeforeValidator(_integral)
"""Put last in an integer's ``Annotated`` (after its ``Field`` bounds, which the schema then states)."""
DbId = Annotated[int, PField(ge=1, le=DB_INT_MAX), INTEGRAL]
"""A row id as the API takes it (path, query or body): an id out of this range is refused with 422,
never sent to the database (where it would overflow the column: a 500)."""
DbOffset = Annotated[int, PField(ge=0, le=DB_INT_MAX)]
"""A list offset (SQLite refuses OFFSET beyond 2**63 - 1; nothing has more rows than an id can count)."""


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


ARTIFACT_KEY_MAX = 300
"""The longest artifact key (a relative path: traversals/t<id>/probes/probe_0001.npz and the like)."""


class Artifact(SQLModel, table=True):
    """A file every API replica and worker can read (``app.store``): its key (the path relative to the artifact
    directory, or ``pools/<file>`` for a built pool, relative to the data directory), its sha256 and bytes.
    A key's bytes change only for a traversal's ``state.json`` (its progress); every other key is written once."""

    key: str = Field(primary_key=True, max_length=ARTIFACT_KEY_MAX)
    sha256: str = Field(max_length=64)
    size: int = Field(sa_column=Column(BigInteger(), nullable=False))
    data: bytes = Field(sa_column=Column(LargeBinary(), nullable=False))
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))


class Segment(SQLModel, table=True):
    """A segment a person can be asked about: a pool segment (``pool_index``), or one of a checkpoint's stored
    probe segments (``checkpoint_id``, ``probe_index``; ``pool_index`` None): a gait the traversal produced.
    ``pool_key`` is the pool either is read against (a probe segment's: the pool its traversal ran on)."""

    __table_args__ = (
        UniqueConstraint("pool_key", "pool_index"),
        UniqueConstraint("checkpoint_id", "probe_index", name="uq_segment_checkpoint_probe"),
    )
    id: int | None = Field(default=None, primary_key=True)
    task: str = Field(max_length=16)
    pool_key: str = Field(max_length=64, index=True)
    pool_index: int | None = None
    checkpoint_id: int | None = Field(
        default=None,
        sa_column=Column(
            Integer, ForeignKey("checkpoint.id", name="fk_segment_checkpoint_id_checkpoint"), index=True, nullable=True
        ),
    )
    probe_index: int | None = None
    """the segment's index in its checkpoint's stored probe file (probes.load_probe), alive or not"""


class QueryPurpose(StrEnum):
    """Why a pair was put to a user (crud.draw_query); stored as these strings."""

    uniform = "uniform"
    """drawn at random (strategy uniform, or nothing better left)."""
    first = "first"
    """the fixed diversity-spread first set of a user with no reward model yet (queries.first_set)."""
    active = "active"
    """from the user's latest model's prepared list: the pairs its ensemble disagrees on most."""
    heldout = "heldout"
    """the user's fixed held-out set of uniform pairs: never trained on; the accuracy the service reports."""


class PairQuery(SQLModel, table=True):
    """A pair of pool segments put to a user: ``seg_a`` is the pair's first segment, the answer 'a'
    (shown on the left of the labelling page), ``seg_b`` the second, 'b'."""

    __tablename__ = "query"
    __table_args__ = (UniqueConstraint("user_id", "seg_a", "seg_b"),)
    id: int | None = Field(default=None, primary_key=True)
    user_id: int = Field(foreign_key="user.id", index=True)
    seg_a: int = Field(foreign_key="segment.id")
    seg_b: int = Field(foreign_key="segment.id")
    purpose: str = Field(default=QueryPurpose.uniform, max_length=16)
    """a QueryPurpose: how the pair was chosen."""
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))


class Preference(SQLModel, table=True):
    id: int | None = Field(default=None, primary_key=True)
    query_id: int = Field(foreign_key="query.id", unique=True)
    user_id: int = Field(foreign_key="user.id", index=True)
    choice: str = Field(max_length=8)
    """a (the query's first segment, seg_a, preferred) | b (seg_b) | equal | skip (trains on nothing)."""
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))


class RewardModel(SQLModel, table=True):
    __table_args__ = (UniqueConstraint("user_id", "version"),)
    id: int | None = Field(default=None, primary_key=True)
    user_id: int = Field(foreign_key="user.id", index=True)
    version: int
    accuracy: float | None = None
    heldout_pairs: int | None = None
    """the decided held-out answers (not equal, not skipped) ``accuracy`` is measured on (None: trained before
    migration 0012 recorded it)."""
    label_count: int = 0
    bank_path: str = Field(max_length=500)
    bank_index: int
    job_id: int | None = Field(default=None, foreign_key="job.id")
    labels_through: int | None = None
    """the highest preference id its training read (None: trained before migration 0007 recorded it)."""
    members: int = 1
    """the user's models in the bank file (an ensemble): rows bank_index * members ... + members - 1."""
    query_plan: list | None = Field(default=None, sa_column=Column(JSON, nullable=True))
    """the pairs [seg_a, seg_b] (segment ids) this model's ensemble disagrees on most, most first, prepared by
    the worker when it trained; the user's next active queries come from it (None: no ensemble, or none)."""
    created_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))


class JobKind(StrEnum):
    """What a job runs (the worker's executor table is keyed by these); stored as these strings."""

    pool_build = "pool_build"
    train_reward_models = "train_reward_models"
    traversal = "traversal"


class JobStatus(StrEnum):
    """A job's state (a traversal row's status uses the same words); stored as these strings."""

    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


JOB_FINAL = (JobStatus.succeeded, JobStatus.failed, JobStatus.cancelled)
"""States a job never leaves."""


class Job(SQLModel, table=True):
    id: int | None = Field(default=None, primary_key=True)
    kind: str = Field(max_length=32, index=True)
    """a JobKind (a plain string column: no SQL enum type)."""
    status: str = Field(default=JobStatus.queued, max_length=16, index=True)
    """a JobStatus (a plain string column: no SQL enum type)."""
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


class TraversalRun(SQLModel, table=True):
    """One run of the CurriPO traversal by the service (the core's class is ``curripo_core.traversal.Traversal``)."""

    __tablename__ = "traversal"
    id: int | None = Field(default=None, primary_key=True)
    job_id: int = Field(foreign_key="job.id", index=True)
    status: str = Field(default=JobStatus.queued, max_length=16)
    params: dict = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))
    user_ids: list = Field(default_factory=list, sa_column=Column(JSON, nullable=False))
    bank_path: str | None = Field(default=None, max_length=500)
    """before migration 0006, the one bank file of every user (today: ``bank_members``)."""
    bank_members: list | None = Field(default=None, sa_column=Column(JSON, nullable=True))
    """per user of ``user_ids``, [bank file, index in it, K]: that user's latest reward models when the
    traversal was asked for, K of them at rows index * K ... (users trained in different jobs sit in different
    files; an entry without K, stored before ensembles, is one model)."""
    stop_reason: str | None = Field(default=None, max_length=32)
    stop_detail: str | None = Field(default=None, max_length=500)
    """why the traversal stopped, in words (the core's ``stop_explained``); says "no stage ran" if so."""
    stage_count: int = 0
    env_steps: int = 0
    """env steps of this traversal's own stages (a continued one's inherited stages are its parent's)."""
    continued_from: int | None = Field(default=None, foreign_key="traversal.id")
    """the finished traversal whose wake this one grows (``POST /traversals {"continue": id}``); None: from pi_0."""
    inherited: int = 0
    """checkpoints taken from that wake (wake indices 0 .. inherited - 1); the stages after them are grown."""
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


class AssignedBy(StrEnum):
    """How a user's served checkpoint was chosen (Eq. serve both times); stored as these strings."""

    traversal = "traversal"
    """by the traversal that covered the user, over its own probes."""
    onboarding = "onboarding"
    """for a user who joined after that traversal: over the wake's stored probe segments, read by the
    user's own newest model the moment it was trained (no rollout, no stage)."""


class Assignment(SQLModel, table=True):
    user_id: int = Field(foreign_key="user.id", primary_key=True)
    checkpoint_id: int = Field(foreign_key="checkpoint.id")
    traversal_id: int = Field(foreign_key="traversal.id")
    competence: float
    how: str = Field(default=AssignedBy.traversal, max_length=16)
    """an AssignedBy (a plain string column)."""
    updated_at: datetime = Field(default_factory=utcnow, sa_column=Column(DateTime(timezone=True), nullable=False))


# ====================================================================== API shapes
class Strict(BaseModel):
    """A request body: unknown fields and loose types (a string for a number, a bool for an int) are refused."""

    model_config = ConfigDict(extra="forbid", strict=True)


UtcDateTime = Annotated[datetime, AfterValidator(as_utc)]
"""A time in an answer: always with its UTC offset, on either database."""

NO_CONTROL = r"^[^\x00-\x1f\x7f-\x9f]+$"
"""Free text the service stores (a name): no control character (C0, DEL, C1; PostgreSQL refuses NUL).
Lone surrogates are refused by the JSON parsing itself."""
Name = Annotated[str, PField(min_length=1, max_length=200, pattern=NO_CONTROL)]


class Problem(BaseModel):
    """A refusal (every 4xx but 422, and 503): what went wrong, in words. A 422 has FastAPI's shape
    (HTTPValidationError: a list of {loc, msg, type}), the service's own 422s too (``deps.unprocessable``)."""

    detail: str


TargetValue = Annotated[float, PField(ge=-100, le=100, allow_inf_nan=False)]
MIN_SCALE = 1e-3
"""The smallest eta and bandwidth taken: below it the utility is a spike that scores 0 for any
behaviour but the exact target, so G would measure nothing (5e-324 was accepted; docs/decisions.md)."""
Eta = Annotated[float, PField(ge=MIN_SCALE, le=100, allow_inf_nan=False)]


class ScriptedProfile(Strict):
    """A scripted user's ground truth (Eq. per-step-utility): g(d) = exp(-||(d - target) / eta||^2 / bandwidth).
    ``target`` and ``eta`` have one entry per feature of the service's task."""

    target: list[TargetValue] = PField(min_length=1, max_length=16)
    eta: list[Eta] = PField(min_length=1, max_length=16)
    bandwidth: float = PField(ge=MIN_SCALE, le=100, allow_inf_nan=False)


# -- users
class UserCreate(Strict):
    name: Name
    scripted: ScriptedProfile | None = None


class UserCreated(BaseModel):
    id: int
    name: str
    token: str
    """the user's bearer token, shown this once (stored hashed)."""


class RewardModelPublic(BaseModel):
    version: int
    accuracy: float | None
    """held-out accuracy: on the person's answers to held-out pairs, which the model never trained on."""
    heldout_pairs: int | None
    """how many decided held-out answers ``accuracy`` rests on (None: a model trained before this was kept)."""
    label_count: int


class PolicyRef(BaseModel):
    checkpoint_id: int
    competence: float
    traversal_id: int
    how: AssignedBy
    """traversal: chosen by the traversal that covered this user; onboarding: the user joined after it, and
    its own model chose from that traversal's wake."""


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


# -- queries and preferences
Choice = Annotated[
    Literal["a", "b", "equal", "skip"],
    PField(
        description="a: the pair's first segment (segments[0], seg_a; the left one on the labelling page) is "
        "better; b: the second; equal; skip: no answer (trains on nothing)"
    ),
]


class QueryPublic(BaseModel):
    query_id: int
    segments: list[int] = PField(description="the pair's segment ids [a, b]: the answer 'a' means segments[0]")
    purpose: QueryPurpose = QueryPurpose.uniform
    """how the pair was chosen."""


class PreferenceItem(Strict):
    query_id: DbId
    choice: Choice


class PreferenceBody(Strict):
    """One answer ``{query_id, choice}`` or a batch ``{items: [...]}`` (each query once), not both."""

    model_config = ConfigDict(
        json_schema_extra={"oneOf": [{"required": ["query_id", "choice"]}, {"required": ["items"]}]}
    )

    query_id: DbId | None = None
    choice: Choice | None = None
    items: list[PreferenceItem] | None = PField(default=None, min_length=1, json_schema_extra={"uniqueItems": True})

    @model_validator(mode="after")
    def _one_form(self) -> PreferenceBody:
        if self.items is not None:
            if self.query_id is not None or self.choice is not None:
                raise ValueError("send either {query_id, choice} or {items: [...]}, not both")
            ids = [it.query_id for it in self.items]
            if len(set(ids)) != len(ids):
                raise ValueError("a query_id appears twice in one batch")
        elif self.query_id is None or self.choice is None:
            raise ValueError("a preference needs query_id and choice (a | b | equal | skip), or items")
        return self

    def answers(self) -> list[PreferenceItem]:
        if self.items is not None:
            return self.items
        assert self.query_id is not None and self.choice is not None  # _one_form
        return [PreferenceItem(query_id=self.query_id, choice=self.choice)]


class PreferencesStored(BaseModel):
    stored: int
    """answers written by this request."""
    already: int
    """answers this request repeats (the same answer stored before: idempotent)."""
    label_count: int
    """the user's answers that train (all but skip)."""


class PreferencePublic(BaseModel):
    query_id: int
    segments: list[int] = PField(description="the pair's segment ids [a, b]")
    choice: Choice
    created_at: UtcDateTime


class UndonePublic(BaseModel):
    """The answer an undo removed; its query is unanswered again (the label page shows it next)."""

    query_id: int
    segments: list[int] = PField(description="the pair's segment ids [a, b]")
    choice: Choice
    created_at: UtcDateTime
    trained_on: bool
    """whether the user's newest reward model was trained with this answer: that model keeps what it learned
    from it until the user's next training, which leaves it out."""
    label_count: int
    """the user's answers that train (all but skip), after the undo."""


class SegmentPublic(BaseModel):
    id: int
    task: str
    length: int
    feature_names: list[str]
    features: list[list[float]]
    qpos: list[list[float]]
    checkpoint_id: int | None = PField(
        default=None, description="None: a pool segment; else the checkpoint whose probe rollouts produced it"
    )


# -- reward models, traversals, jobs
class TrainBody(Strict):
    user_ids: list[DbId] | None = PField(default=None, min_length=1, max_length=10_000)
    """the users to fit (default: every user with labels)."""


class TrainStarted(BaseModel):
    job_id: int
    user_ids: list[int]


TRAVERSAL_CAPS = {"probe_episodes": 100, "probe_steps": 10_000}
"""The service's own ceiling on the probe's cost per checkpoint; every other integer field (all are
counts: 0 and up) is capped by what the database's integer columns hold (the run's env_steps is one)."""


def attribute_docs(cls: type) -> dict[str, str]:
    """The docstrings under a class's attributes (the string literal after each field), read from its source."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0]
    assert isinstance(body, ast.ClassDef)
    out = {}
    for field_node, doc in zip(body.body, body.body[1:]):
        if (
            isinstance(field_node, ast.AnnAssign)
            and isinstance(field_node.target, ast.Name)
            and isinstance(doc, ast.Expr)
            and isinstance(doc.value, ast.Constant)
            and isinstance(doc.value.value, str)
        ):
            out[field_node.target.id] = inspect.cleandoc(doc.value.value)
    return out


class TraversalParamsBase(Strict):
    """Any field of the core's TraversalConfig (its defaults; unknown fields refused). Its own rules
    (TraversalConfig.__post_init__) decide what is valid: a value they refuse answers 422."""

    @model_validator(mode="after")
    def _core_rules(self) -> TraversalParamsBase:
        cfg = self.config()  # its ValueError becomes a validation error: 422
        # a traversal stops once past its budget, by up to a round of stages (and a rollout of each): its
        # env_steps, an integer column, must hold the most it can run
        most = cfg.budget_steps + (cfg.parallel + 1) * cfg.stage_steps
        if most > DB_INT_MAX:
            raise ValueError(
                f"budget_steps + (parallel + 1) x stage_steps is {most:,}: a traversal's env steps must stay within "
                f"{DB_INT_MAX:,}"
            )
        return self

    def config(self) -> TraversalConfig:
        return TraversalConfig(**self.model_dump())


SERVICE_HIDDEN_FIELDS = frozenset({"reward_kappa"})
"""TraversalConfig fields the service does not offer: the stage reward's pessimism (mean - kappa std of the
members' rewards), never measured to help (issue 17 chose lcb_kappa, the rules' bound, and left the stage reward
at the members' mean). A request naming one is refused, 422, not silently ignored."""


def _traversal_params() -> type[TraversalParamsBase]:
    """TraversalParams, field for field from TraversalConfig: name, type, default (the core's, or the
    service's own in SERVICE_TRAVERSAL_DEFAULTS), docstring as description; each field's range is the
    core's own (TRAVERSAL_BOUNDS, CHOICES) as the schema states it, and integers stay inside an integer
    column (the rules that tie fields together are checked by the core, 422)."""
    docs = attribute_docs(TraversalConfig)
    hints = get_type_hints(TraversalConfig)
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(TraversalConfig):
        if f.name in SERVICE_HIDDEN_FIELDS:
            continue
        t, default, doc = hints[f.name], SERVICE_TRAVERSAL_DEFAULTS.get(f.name, f.default), docs.get(f.name)
        if t is bool:
            fields[f.name] = (bool, PField(default, description=doc))
        elif t is int:
            lo, hi = TRAVERSAL_BOUNDS.get(f.name, (0, None))
            cap = min(v for v in (hi, TRAVERSAL_CAPS.get(f.name, DB_INT_MAX)) if v is not None)
            bounded = Annotated[int, PField(ge=int(lo), le=int(cap)), INTEGRAL]
            fields[f.name] = (bounded, PField(default, description=doc))
        elif t is float:
            lo, hi = TRAVERSAL_BOUNDS[f.name]  # every float of the core's is bounded there
            fields[f.name] = (float, PField(default, description=doc, ge=lo, le=hi, allow_inf_nan=False))
        elif f.name in CHOICES:
            fields[f.name] = (Literal[CHOICES[f.name]], PField(default, description=doc))  # type: ignore[valid-type]
        elif t is str:
            fields[f.name] = (str, PField(default, description=doc, min_length=1, max_length=64, pattern=NO_CONTROL))
        else:
            raise TypeError(f"TraversalConfig.{f.name} is a {t}: give it an API shape in app.models._traversal_params")
    return create_model("TraversalParams", __base__=TraversalParamsBase, __doc__=TraversalParamsBase.__doc__, **fields)


if TYPE_CHECKING:
    TraversalParams = TraversalParamsBase
else:
    TraversalParams = _traversal_params()


class TraversalBody(Strict):
    params: TraversalParams | None = None
    """the traversal's settings (default: the service's; with ``continue``: the parent's, each field given
    here replacing the parent's)."""
    user_ids: list[DbId] | None = PField(default=None, min_length=1, max_length=10_000)
    """the users to cover (default: every user with a trained reward model), each by its latest model."""
    continue_from: DbId | None = PField(default=None, alias="continue")
    """a finished traversal whose wake this one grows: its checkpoints are re-read from their stored probe
    segments by every user's current model, and stages run only for the users it does not cover, with a
    budget of their own (docs/decisions.md, "a wake that grows")."""


class TraversalStarted(BaseModel):
    traversal_id: int
    job_id: int
    user_ids: list[int]
    """whom it covers."""


class TraversalSummary(BaseModel):
    id: int
    job_id: int
    status: JobStatus
    stage_count: int
    env_steps: int
    stop_reason: str | None
    stop_detail: str | None = None
    """why it stopped, in words; a traversal that ran no stage serves every user pi_0 and says so here."""
    user_ids: list[int]
    """whom it covers."""
    created_at: UtcDateTime
    continued_from: int | None = None
    """the traversal whose wake this one grew (None: it grew from pi_0)."""
    inherited: int = 0
    """checkpoints taken from that wake; ``stage_count`` and ``env_steps`` count only this traversal's own."""


class CompetenceCell(BaseModel):
    c: float
    """C(w, u): the probe's competence of the checkpoint for the user (a pool percentile, 0..1)."""
    g: float | None
    """G(w, u): the scripted user's ground-truth satisfaction (None for a person)."""


class WakeNodePublic(BaseModel):
    checkpoint_id: int
    parent_id: int | None
    user_id: int | None
    """the user whose reward model the stage optimised (None for pi_0)."""
    stage: int
    inherited: bool = False
    """taken from the wake this traversal continued (its stage ran there); False: a stage of this traversal."""


class AgreementPublic(BaseModel):
    """Policy-level agreement of the reward models with the ground truth (curripo_core.metrics.policy_agreement)
    over the traversal's scripted users; per-user tables keyed by user id."""

    user_ids: list[int]
    checkpoint_ids: list[int]
    per_user: dict[str, float | None]
    mean: float | None
    worst: float | None
    worst_user: int | None
    defined: int
    checkpoints: int
    serve_regret: dict[str, float | None]
    mean_serve_regret: float | None


class TraversalPublic(TraversalSummary):
    params: dict[str, Any]
    coverage: dict[str, float]
    """C_k(u) by user id: the best competence over the wake."""
    competence: dict[str, dict[str, CompetenceCell]]
    """checkpoint id -> user id -> its cell."""
    agreement: AgreementPublic | None
    """None when the traversal has no scripted user."""
    wake: list[WakeNodePublic]
    """the checkpoints in creation order (a tree: each parent comes before its children)."""


class JobPublic(BaseModel):
    id: int
    kind: str = PField(description=f"what it runs: {' | '.join(JobKind)} (a kind no executor knows fails)")
    status: JobStatus
    progress: float
    message: str
    error: str | None
    created_at: UtcDateTime
    started_at: UtcDateTime | None
    finished_at: UtcDateTime | None
    result: dict[str, Any] | None = None


# -- policies and actions
class PolicyPublic(PolicyRef):
    obs_dim: int
    act_dim: int


class ActBody(Strict):
    """Exactly one of ``observation`` (one) or ``observations`` (a batch)."""

    model_config = ConfigDict(
        json_schema_extra={"oneOf": [{"required": ["observation"]}, {"required": ["observations"]}]}
    )

    observation: list[float] | None = None
    observations: list[list[float]] | None = None
    deterministic: bool = True

    @model_validator(mode="after")
    def _one_form(self) -> ActBody:
        if (self.observation is None) == (self.observations is None):
            raise ValueError("send exactly one of observation (a list) or observations (a list of lists)")
        return self


class ActionPublic(BaseModel):
    action: list[float]


class ActionsPublic(BaseModel):
    actions: list[list[float]]


# -- the labelling page
LabelCode = Annotated[str, PField(min_length=8, max_length=200, pattern=r"^[A-Za-z0-9_-]+$")]
"""A link's code (``secrets.token_urlsafe``: URL-safe base64)."""


class LabelLinkPublic(BaseModel):
    url: str
    expires_at: UtcDateTime


class SessionBody(Strict):
    code: LabelCode


class LabelSessionPublic(BaseModel):
    user_id: int
    name: str


class AnswerBody(Strict):
    """The person's answer (left = a, right = b)."""

    query_id: DbId
    choice: Choice


class PageUser(BaseModel):
    id: int
    name: str


class PageRewardModel(BaseModel):
    version: int
    accuracy: float | None
    """None until it rests on ``heldout_needed`` decided held-out answers (or when there is none)."""
    heldout_pairs: int | None
    heldout_needed: int


class PagePolicy(BaseModel):
    checkpoint_id: int
    competence: float
    how: AssignedBy


class PageStatus(BaseModel):
    """Who is labelling, how many pairs they answered, whether their reward model and policy exist."""

    user: PageUser
    answered: int
    reward_model: PageRewardModel | None
    policy: PagePolicy | None


class PageRobot(PageStatus):
    """The "my robot" view: the person's served robot beside the pool segment their own model rates best."""

    checkpoint_id: int
    how: AssignedBy
    scene_url: str


class PageUndone(PageStatus):
    """The status after an undo, and what it removed (its pair is the next one shown again)."""

    undone: UndonePublic


class PageCamera(BaseModel):
    """viser's initial camera (open: the page's scene settings grow with it)."""

    model_config = ConfigDict(extra="allow")
    position: list[float]
    look_at: list[float]
    up: list[float]
    fov: float | None = None


class PageUpcoming(BaseModel):
    """The pair after this one, so that the page loads its scene while the person watches this one."""

    query_id: int
    segments: list[int]
    scene_url: str


class PageQuery(PageStatus):
    """The next pair and how to show it (open: what the page needs to show a pair may grow)."""

    model_config = ConfigDict(extra="allow")
    query_id: int
    segments: list[int] = PField(description="[a, b]: a plays in the left lane, b in the right")
    task: str
    instruction: str
    """what the person judges (the operator's words for this task: ``CURRIPO_LABEL_INSTRUCTION``)."""
    upcoming: PageUpcoming | None
    """None when no further pair can be drawn for this user."""
    scene_url: str
    slowdown: float
    camera: PageCamera
