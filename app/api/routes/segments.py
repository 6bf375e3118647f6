"""Pool segments, enough to replay one on screen or for a scripted client to judge it."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request

from ...models import Segment, SegmentPublic
from ..deps import CallerDep, SessionDep

router = APIRouter(tags=["segments"])


@router.get("/segments/{segment_id}", response_model=SegmentPublic)
def get_segment(segment_id: int, request: Request, session: SessionDep, _: CallerDep) -> SegmentPublic:
    seg = session.get(Segment, segment_id)
    pool_state = request.app.state.pool
    if seg is None or seg.pool_key != pool_state.key:
        raise HTTPException(404, f"segment {segment_id} not found")
    assert seg.id is not None  # a row read from the table has its primary key
    pool = pool_state.get()
    if pool is None:
        raise HTTPException(503, "the behaviour pool is not loaded yet")
    s = pool.segments
    i = seg.pool_index
    qpos = s.qpos[i].tolist() if s.qpos is not None else []
    return SegmentPublic(
        id=seg.id,
        task=pool.task.name,
        length=s.length,
        feature_names=list(pool.task.features),
        features=s.features[i].astype(float).tolist(),
        qpos=qpos,
    )
