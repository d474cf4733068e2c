"""`/v1/scenes`: upload (raw body, `?filename=room.glb&up_axis=z&unit_scale=1`), list, delete."""

from __future__ import annotations

import asyncio
from typing import Literal

from fastapi import APIRouter, Query, Request, Response

from service.deps import AdminAuth, ManagerDep, SettingsDep, SubscribeAuth
from service.errors import PayloadTooLarge
from service.manager import NotFound
from service.responses import SceneInfo
from service.scenes import SceneTooLarge

router = APIRouter(prefix="/v1/scenes", tags=["scenes"])


@router.post("", status_code=201, dependencies=[AdminAuth], response_model=SceneInfo)
async def upload_scene(
    request: Request,
    manager: ManagerDep,
    settings: SettingsDep,
    filename: str = Query(..., min_length=1, max_length=200),
    up_axis: Literal["y", "z"] = "y",
    unit_scale: float = Query(1.0, gt=0),
    name: str = Query("", max_length=64),
) -> SceneInfo:
    limit = settings.max_upload_bytes
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(f"upload of {declared} bytes exceeds the limit of {limit} bytes")
    chunks: list[bytes] = []
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(f"upload exceeds the limit of {limit} bytes")
        chunks.append(chunk)
    try:  # saving, loading, subsampling and hashing block: a worker thread, never the loop
        entry = await asyncio.to_thread(
            manager.scenes.add_upload,
            b"".join(chunks),
            filename,
            up_axis=up_axis,
            unit_scale=unit_scale,
            name=name or filename,
        )
    except SceneTooLarge as exc:
        raise PayloadTooLarge(str(exc)) from None
    return entry.describe()


@router.get("", dependencies=[SubscribeAuth], response_model=list[SceneInfo])
async def list_scenes(manager: ManagerDep) -> list[SceneInfo]:
    return [e.describe() for e in manager.scenes.list()]


@router.get("/{scene_id}", dependencies=[SubscribeAuth], response_model=SceneInfo)
async def get_scene(scene_id: str, manager: ManagerDep) -> SceneInfo:
    entry = manager.scenes.get(scene_id)
    if entry is None:
        raise NotFound(f"no scene {scene_id!r}")
    return entry.describe()


@router.delete(
    "/{scene_id}",
    status_code=204,
    dependencies=[AdminAuth],
    response_class=Response,
    response_model=None,
)
async def delete_scene(scene_id: str, manager: ManagerDep) -> Response:
    manager.delete_scene(scene_id)  # on the loop: it reads the sessions' state
    return Response(status_code=204)
