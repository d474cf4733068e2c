"""`/v1/sessions`: create, list, get, delete; replace a session's OSC outputs.

Session objects leave out the fields their kind lacks (an ingest source's counters, a vmc
output's points) rather than sending them as null: hence `response_model_exclude_unset`.
"""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.deps import AdminAuth, ManagerDep, SessionDep, SubscribeAuth
from service.responses import OutputStatus, SessionStatus
from service.schemas import OutputSpec, SessionCreate

router = APIRouter(prefix="/v1/sessions", tags=["sessions"])


@router.post(
    "",
    status_code=201,
    dependencies=[AdminAuth],
    response_model=SessionStatus,
    response_model_exclude_unset=True,
)
async def create_session(body: SessionCreate, manager: ManagerDep) -> SessionStatus:
    session = await manager.create(body)
    return session.describe()


@router.get(
    "",
    dependencies=[SubscribeAuth],
    response_model=list[SessionStatus],
    response_model_exclude_unset=True,
)
async def list_sessions(manager: ManagerDep) -> list[SessionStatus]:
    return [s.describe() for s in manager.sessions.values()]


@router.get(
    "/{session_id}",
    dependencies=[SubscribeAuth],
    response_model=SessionStatus,
    response_model_exclude_unset=True,
)
async def get_session(session: SessionDep) -> SessionStatus:
    return session.describe()


@router.delete(
    "/{session_id}",
    status_code=204,
    dependencies=[AdminAuth],
    response_class=Response,
    response_model=None,
)
async def delete_session(session_id: str, manager: ManagerDep) -> Response:
    await manager.delete(session_id)
    return Response(status_code=204)


@router.put(
    "/{session_id}/outputs",
    dependencies=[AdminAuth],
    response_model=list[OutputStatus],
    response_model_exclude_unset=True,
)
async def put_outputs(
    body: list[OutputSpec], session: SessionDep, manager: ManagerDep
) -> list[OutputStatus]:
    outputs = await manager.set_outputs(session, body)
    return [out.describe() for out in outputs]
