"""`/v1/sessions/{id}/calibration`: apply a stored calibration, or capture one now."""

from __future__ import annotations

from fastapi import APIRouter

from drivers.calibration import Calibration
from service.deps import AdminAuth, SessionDep, SubscribeAuth
from service.responses import CalibrationInfo
from service.schemas import CalibrationRequest

router = APIRouter(prefix="/v1/sessions/{session_id}/calibration", tags=["calibration"])


@router.post("", dependencies=[AdminAuth], response_model=CalibrationInfo)
async def calibrate(session: SessionDep, body: CalibrationRequest) -> CalibrationInfo:
    if body.calibration is not None:
        cal = Calibration.from_json(body.calibration)
        session.set_calibration(cal)
    else:
        # The user holds still in the pose now: use the last `window_s` of raw samples (cheap:
        # means over a few hundred samples, so it runs on the loop, beside the deque it reads).
        cal = session.calibrate_from_capture(
            window_s=body.window_s,
            pose=body.pose,
            height_m=body.height_m,
            floor_y=body.floor_y,
            recenter=body.recenter,
        )
    return CalibrationInfo.model_validate(cal.to_json())


@router.get("", dependencies=[SubscribeAuth], response_model=CalibrationInfo | None)
async def get_calibration(session: SessionDep) -> CalibrationInfo | None:
    cal = session.calibration
    return CalibrationInfo.model_validate(cal.to_json()) if cal else None
