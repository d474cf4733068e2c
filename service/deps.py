"""FastAPI dependencies (Annotated aliases): settings, the session manager, auth per scope."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

from fastapi import Depends, Request, WebSocket

from service.auth import Scope, authorize, token_from
from service.core.config import Settings
from service.manager import SessionManager
from service.session import Session


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_manager(request: Request) -> SessionManager:
    manager: SessionManager = request.app.state.manager
    return manager


SettingsDep = Annotated[Settings, Depends(get_settings)]
ManagerDep = Annotated[SessionManager, Depends(get_manager)]


def require(scope: Scope) -> Callable[[Request], None]:
    def check(request: Request) -> None:
        token = token_from(request.headers, request.query_params)
        host = request.client.host if request.client else None
        authorize(request.app.state.settings, scope, token, host)

    return check


AdminAuth = Depends(require(Scope.ADMIN))
SubscribeAuth = Depends(require(Scope.SUBSCRIBE))


def get_session(session_id: str, manager: ManagerDep) -> Session:
    return manager.get(session_id)


SessionDep = Annotated[Session, Depends(get_session)]


def authorize_ws(websocket: WebSocket, scope: Scope) -> None:
    token = token_from(websocket.headers, websocket.query_params)
    host = websocket.client.host if websocket.client else None
    authorize(websocket.app.state.settings, scope, token, host)
