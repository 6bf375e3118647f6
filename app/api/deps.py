"""Annotated dependencies: the database session, the caller (admin or a user) and who may act as a user;
the service's own 422 (``unprocessable``) and the refusals a route declares (``refusals``)."""

from __future__ import annotations

import functools
import hashlib
import inspect
import secrets
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, status
from fastapi.routing import APIRoute
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlmodel import Session, col, select
from starlette.concurrency import run_in_threadpool

from ..models import DbId, Problem, User

bearer = HTTPBearer(auto_error=False)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8", "surrogateescape")).hexdigest()


def get_session(request: Request) -> Iterator[Session]:
    """The request's session. It takes a pooled connection at its first query, which the endpoint
    makes, in the endpoint's worker thread; ``SessionRoute`` closes it (the connection back to the pool)
    in that same thread as the endpoint returns. Only endpoints may ask for it (a test checks every
    route): a dependency that queried it would hold the connection across the await to the endpoint."""
    with Session(request.app.state.engine, expire_on_commit=False) as s:
        yield s


SessionDep = Annotated[Session, Depends(get_session)]


def _closing_sessions(endpoint: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(endpoint)  # FastAPI reads the signature and its names through __wrapped__
    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            return endpoint(*args, **kwargs)
        finally:
            for v in kwargs.values():
                if isinstance(v, Session):
                    v.close()

    return run


class SessionRoute(APIRoute):
    """Every route of the service. A sync endpoint runs in a worker thread; its session is closed in
    that thread when it returns, so no request holds a pooled connection across an await (FastAPI's
    own clean-up of a yield dependency runs later, as another task on the event loop: were the loop
    stalled, or the pool empty, the connections it would free could not come back; the measured
    freeze of issue 18). The answer is then built from loaded attributes (``expire_on_commit=False``)."""

    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        if not inspect.iscoroutinefunction(endpoint):
            endpoint = _closing_sessions(endpoint)
        super().__init__(path, endpoint, **kwargs)


@dataclass
class Caller:
    admin: bool
    user_id: int | None = None


CredDep = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


def get_caller(request: Request, cred: CredDep) -> Caller:
    """A sync dependency (a worker thread): a token not known from memory is looked up in a session of
    its own, opened and closed in that thread."""
    return resolve_caller(request, cred)


def cached_caller(state: Any, token: str) -> Caller | None:
    """Who holds this bearer token, from memory alone: the admin, a user already in the token cache,
    or None (not known here: the database must say)."""
    # bytes, not str: compare_digest refuses non-ASCII str (a TypeError, i.e. a 500 for "Bearer é")
    if secrets.compare_digest(token.encode("utf-8", "surrogateescape"), state.admin_token.encode()):
        return Caller(admin=True)
    uid = state.token_cache.get(hash_token(token))
    return None if uid is None else Caller(admin=False, user_id=uid)


def _token(cred: HTTPAuthorizationCredentials | None) -> str:
    if cred is None or cred.scheme.lower() != "bearer" or not cred.credentials:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer token (Authorization: Bearer <token>)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return cred.credentials


def _look_up(state: Any, token: str) -> Caller:
    """The user whose token this is, from the database (a short session of its own: blocking, so never
    on the event loop); remembered in the token cache."""
    th = hash_token(token)
    with Session(state.engine) as own:
        uid = own.exec(select(User.id).where(col(User.token_hash) == th)).first()
    if uid is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "invalid token", headers={"WWW-Authenticate": "Bearer"})
    state.token_cache[th] = uid
    return Caller(admin=False, user_id=uid)


def resolve_caller(request: Request, cred: HTTPAuthorizationCredentials | None) -> Caller:
    """Admin, or the user whose token this is (token hash -> id cached in memory; the database only on
    a miss). Blocking on a miss: call it from a worker thread (a sync route or dependency)."""
    token = _token(cred)
    state = request.app.state
    known = cached_caller(state, token)
    return known if known is not None else _look_up(state, token)


async def resolve_caller_async(request: Request, cred: HTTPAuthorizationCredentials | None) -> Caller:
    """``resolve_caller`` for the event loop: from memory there, a miss looked up in a worker thread."""
    token = _token(cred)
    state = request.app.state
    known = cached_caller(state, token)
    return known if known is not None else await run_in_threadpool(_look_up, state, token)


CallerDep = Annotated[Caller, Depends(get_caller)]


def require_admin(caller: CallerDep) -> Caller:
    if not caller.admin:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this needs the admin token")
    return caller


AdminDep = Annotated[Caller, Depends(require_admin)]


def not_found(what: str, ident: int) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"{what} {ident} not found")


def unprocessable(msg: str, *loc: str | int) -> HTTPException:
    """The service's own 422 (a check the request's models cannot make: it needs the task, the policy
    or the database), in the one documented shape of every 422: FastAPI's validation errors."""
    return HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, [{"loc": list(loc), "msg": msg, "type": "value_error"}])


def user_or_admin(caller: Caller, session: Session, user_id: int) -> User:
    """The user ``user_id`` if the caller is that user or the admin; another user's id reads as 404,
    exactly like an unknown id, so ids of others cannot be probed."""
    if not (caller.admin or caller.user_id == user_id):
        raise not_found("user", user_id)
    user = session.get(User, user_id)
    if user is None:
        raise not_found("user", user_id)
    return user


def self_only(caller: Caller, user_id: int) -> int:
    """Who may act as ``user_id`` (its queries, preferences, actions): only that user itself; anyone
    else: 404 (the admin: 403). The /act fast path asks this very function."""
    if caller.admin:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "only the user itself may do this (use its token)")
    if caller.user_id != user_id:
        raise not_found("user", user_id)
    return user_id


async def acting_user(request: Request, user_id: DbId, cred: CredDep) -> int:
    """The dependency of /act: the caller must be ``user_id`` itself. Async: a warm token never leaves
    the event loop; a cold one (or a bogus one) is looked up in a worker thread, never on the loop."""
    return self_only(await resolve_caller_async(request, cred), user_id)


ActorDep = Annotated[int, Depends(acting_user)]


# -- the answers a route declares besides its success (OpenAPI ``responses``) ----------------------
REFUSALS: dict[int, str] = {
    400: "The body could not be read",
    401: "No bearer token, or one the service does not know (or no labelling session)",
    403: "The token is valid but may not do this (admin only, or the user itself only)",
    404: "No such resource (another user's resources read exactly like unknown ids)",
    409: "The request conflicts with the stored state",
    410: "Gone: the resource belongs to another behaviour pool than the one loaded, or its stored file is gone",
    413: "The body is too large, or holds too many items",
    503: "Not ready yet (the behaviour pool is being built); try again later",
}


BODY = (400, 413)
"""What any route that reads a body may answer besides: a body that cannot be read, one over the size limit."""


def refusals(*codes: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` for a route: each of these codes answered with ``{"detail": "<what went wrong>"}``.
    422 needs no entry: FastAPI declares it (HTTPValidationError), and the service's own 422s take that
    shape (``unprocessable``)."""
    return {c: {"model": Problem, "description": REFUSALS[c]} for c in codes}
