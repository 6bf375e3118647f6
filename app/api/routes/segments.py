"""Segments (the pool's, or a traversal's stored probe segments), enough to replay one on screen or for a
scripted client to judge it."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, status

from ...models import DbId, Segment, SegmentPublic, pk
from ..deps import CallerDep, SessionDep, SessionRoute, not_found, refusals

router = APIRouter(tags=["segments"], route_class=SessionRoute)


@router.get("/segments/{segment_id}", response_model=SegmentPublic, responses=refusals(401, 404, 410, 503))
def get_segment(segment_id: DbId, request: Request, session: SessionDep, _: CallerDep) -> SegmentPublic:
    seg = session.get(Segment, segment_id)
    pool_state = request.app.state.pool
    if seg is None:
        raise not_found("segment", segment_id)
    if seg.pool_key != pool_state.key:  # it exists: of an earlier pool (REFUSALS[410]; the pair page says the same)
        raise HTTPException(
            status.HTTP_410_GONE, f"segment {segment_id} is from another behaviour pool than the one loaded"
        )
    pool = pool_state.get()
    if pool is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the behaviour pool is not loaded yet")
    try:
        s = request.app.state.segments.take(session, [seg])
    except FileNotFoundError:
        raise HTTPException(status.HTTP_410_GONE, f"segment {segment_id}'s stored probe file is gone") from None
    return SegmentPublic(
        id=pk(seg),
        task=pool.task.name,
        length=s.length,
        feature_names=list(pool.task.features),
        features=s.features[0].astype(float).tolist(),
        qpos=s.qpos[0].tolist() if s.qpos is not None else [],
        checkpoint_id=seg.checkpoint_id,
    )
