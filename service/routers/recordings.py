"""Recordings: start/stop per session (`/v1/sessions/{id}/recording`), list, download, delete."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Response
from fastapi.responses import FileResponse

from service.deps import AdminAuth, ManagerDep, SessionDep, SettingsDep
from service.manager import NotFound
from service.responses import RecordingEntry, RecordingStatus
from service.schemas import RecordingStart

router = APIRouter(tags=["recordings"], dependencies=[AdminAuth])


@router.post("/v1/sessions/{session_id}/recording", status_code=201, response_model=RecordingStatus)
async def start_recording(
    session: SessionDep, manager: ManagerDep, body: RecordingStart | None = None
) -> RecordingStatus:
    info = manager.start_recording(session, body.name if body else None)
    return info.describe()


@router.delete("/v1/sessions/{session_id}/recording", response_model=RecordingStatus)
async def stop_recording(session: SessionDep) -> RecordingStatus:
    info = session.stop_recording()
    if info is None:
        raise ValueError(f"session {session.id} is not recording")
    return info.describe()


# A file no session knows of has only its name and size: the other fields stay absent.
@router.get(
    "/v1/recordings", response_model=list[RecordingEntry], response_model_exclude_unset=True
)
async def list_recordings(settings: SettingsDep, manager: ManagerDep) -> list[RecordingEntry]:
    live = {
        name: (s.id, info) for s in manager.sessions.values() for name, info in s.recordings.items()
    }
    out: list[RecordingEntry] = []
    directory = settings.recordings_dir
    for path in sorted(directory.glob("*.mcap")) if directory.is_dir() else []:
        if path.name in live:
            sid, info = live[path.name]
            out.append(RecordingEntry(session=sid, **info.describe().model_dump()))
        else:
            out.append(RecordingEntry(name=path.name, bytes=path.stat().st_size))
    return out


@router.get("/v1/recordings/{name}", response_class=FileResponse, response_model=None)
async def download_recording(name: str, settings: SettingsDep) -> FileResponse:
    path = _recording_path(settings.recordings_dir, name)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.delete(
    "/v1/recordings/{name}", status_code=204, response_class=Response, response_model=None
)
async def delete_recording(name: str, settings: SettingsDep, manager: ManagerDep) -> Response:
    path = _recording_path(settings.recordings_dir, name)
    manager.delete_recording(path.name)
    return Response(status_code=204)


def _recording_path(directory: Path, name: str) -> Path:
    path = (directory / name).resolve()
    if path.parent != directory.resolve() or path.suffix != ".mcap" or not path.is_file():
        raise NotFound(f"no recording {name!r}")
    return path
