"""Errors as JSON with a reason: `{"error": "...", ...}` and the matching 4xx status."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

from service.auth import AuthError
from service.manager import Conflict, NotFound, Overloaded, SourceError
from service.paths import PathRefused


class PayloadTooLarge(ValueError):
    pass


def _json(status: int, reason: str, **extra: Any) -> JSONResponse:
    return JSONResponse({"error": reason, **extra}, status_code=status)


def auth_response(exc: AuthError, *, close: bool = False) -> JSONResponse:
    """`close`: the request's body was not read, so the connection cannot carry another one."""
    headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else {}
    if close:
        headers["Connection"] = "close"
    return JSONResponse({"error": exc.reason}, status_code=exc.status, headers=headers)


def install(app: FastAPI) -> None:
    @app.exception_handler(AuthError)
    async def _auth(_: Request, exc: AuthError) -> JSONResponse:
        return auth_response(exc)

    @app.exception_handler(NotFound)
    async def _missing(_: Request, exc: NotFound) -> JSONResponse:
        return _json(404, str(exc.args[0]) if exc.args else "not found")

    @app.exception_handler(Conflict)
    async def _conflict(_: Request, exc: Conflict) -> JSONResponse:
        return _json(409, str(exc))

    @app.exception_handler(Overloaded)
    async def _overloaded(_: Request, exc: Overloaded) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=503, headers={"Retry-After": "5"})

    @app.exception_handler(PathRefused)
    async def _refused(_: Request, exc: PathRefused) -> JSONResponse:
        return _json(403, str(exc))

    @app.exception_handler(SourceError)
    async def _source(_: Request, exc: SourceError) -> JSONResponse:
        return _json(400, str(exc), accepted=exc.accepted)

    @app.exception_handler(PayloadTooLarge)
    async def _too_large(_: Request, exc: PayloadTooLarge) -> JSONResponse:
        return _json(413, str(exc))

    @app.exception_handler(ValueError)
    async def _bad(_: Request, exc: ValueError) -> JSONResponse:
        return _json(400, str(exc))

    @app.exception_handler(FileNotFoundError)
    async def _nofile(_: Request, exc: FileNotFoundError) -> JSONResponse:
        return _json(400, str(exc))

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", "")} for e in exc.errors()]
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        where = ".".join(str(p) for p in first["loc"])
        return _json(422, f"{where}: {first['msg']}", detail=errors)

    @app.exception_handler(HTTPException)
    async def _http(_: Request, exc: HTTPException) -> JSONResponse:
        return _json(exc.status_code, str(exc.detail))
