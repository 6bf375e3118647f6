"""Annotated dependencies: the database session, the caller (admin or a user), the runtime."""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlmodel import Session, select

from ..models import User

bearer = HTTPBearer(auto_error=False)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8", "surrogateescape")).hexdigest()


def get_session(request: Request) -> Iterator[Session]:
    with Session(request.app.state.engine, expire_on_commit=False) as s:
        yield s


SessionDep = Annotated[Session, Depends(get_session)]


@dataclass
class Caller:
    admin: bool
    user_id: int | None = None

    def may_act_as(self, user_id: int) -> bool:
        return self.user_id is not None and self.user_id == user_id


CredDep = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


def get_caller(request: Request, session: SessionDep, cred: CredDep) -> Caller:
    return resolve_caller(request, cred, session)


def resolve_caller(request: Request, cred: HTTPAuthorizationCredentials | None, session: Session | None) -> Caller:
    """Admin, or the user whose token this is (token hash -> id cached in memory; the DB only on a miss,
    through ``session``, or a short-lived one when None)."""
    if cred is None or cred.scheme.lower() != "bearer" or not cred.credentials:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer token (Authorization: Bearer <token>)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    # bytes, not str: compare_digest refuses non-ASCII str (a TypeError, i.e. a 500 for "Bearer é")
    if secrets.compare_digest(
        cred.credentials.encode("utf-8", "surrogateescape"), request.app.state.admin_token.encode()
    ):
        return Caller(admin=True)
    th = hash_token(cred.credentials)
    cache = request.app.state.token_cache
    uid = cache.get(th)
    if uid is not None:
        return Caller(admin=False, user_id=uid)
    if session is None:
        with Session(request.app.state.engine) as own:
            user = own.exec(select(User).where(User.token_hash == th)).first()
    else:
        user = session.exec(select(User).where(User.token_hash == th)).first()
    if user is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "invalid token", headers={"WWW-Authenticate": "Bearer"})
    cache[th] = user.id
    return Caller(admin=False, user_id=user.id)


CallerDep = Annotated[Caller, Depends(get_caller)]


def require_admin(caller: CallerDep) -> Caller:
    if not caller.admin:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this needs the admin token")
    return caller


AdminDep = Annotated[Caller, Depends(require_admin)]


def not_found(what: str, ident: int) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"{what} {ident} not found")


def user_or_admin(caller: Caller, session: Session, user_id: int) -> User:
    """The user ``user_id`` if the caller is that user or the admin; another user's id reads as 404,
    exactly like an unknown id, so ids of others cannot be probed."""
    if not (caller.admin or caller.may_act_as(user_id)):
        raise not_found("user", user_id)
    user = session.get(User, user_id)
    if user is None:
        raise not_found("user", user_id)
    return user


def self_only(caller: Caller, user_id: int) -> int:
    """Only the user itself (queries, preferences, actions); anyone else: 404 (admin: 403)."""
    if caller.admin:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "only the user itself may do this (use its token)")
    if not caller.may_act_as(user_id):
        raise not_found("user", user_id)
    return user_id
