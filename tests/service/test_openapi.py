"""Every REST route declares what it returns: a pydantic model for JSON, an explicit response
class otherwise; the real server's `/openapi.json` carries those schemas."""

from __future__ import annotations

import types
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, Union, get_args, get_origin

import pytest
from fastapi.datastructures import DefaultPlaceholder
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from pydantic import BaseModel
from service_server import Server
from starlette.routing import BaseRoute

from service.app import create_app
from service.core.config import Settings
from service.schemas import SessionState


def _api_routes(routes: Iterable[BaseRoute]) -> Iterator[APIRoute]:
    for route in routes:
        if isinstance(route, APIRoute):
            yield route
        # Newer FastAPI keeps an included router as one entry of `app.routes`.
        elif (inner := getattr(route, "original_router", None)) is not None:
            yield from _api_routes(inner.routes)


def _is_model(annotation: Any) -> bool:
    """A pydantic model, or a list of / an optional one."""
    if isinstance(annotation, type):
        return issubclass(annotation, BaseModel)
    args = [a for a in get_args(annotation) if a is not type(None)]
    known = get_origin(annotation) in (list, Union, types.UnionType)
    return known and bool(args) and all(_is_model(a) for a in args)


@pytest.fixture(scope="module")
def routes(tmp_path_factory: pytest.TempPathFactory) -> list[APIRoute]:
    data_dir: Path = tmp_path_factory.mktemp("openapi")
    app = create_app(Settings(untrained=True, data_dir=data_dir))  # not started: routes only
    found = list(_api_routes(app.routes))
    assert len(found) > 20, "the walk did not reach the included routers"
    return found


def test_json_routes_have_a_model_and_others_a_response_class(routes: list[APIRoute]) -> None:
    for route in routes:
        where = f"{sorted(route.methods)} {route.path}"
        cls = route.response_class
        json_route = isinstance(cls, DefaultPlaceholder) or issubclass(cls, JSONResponse)
        if json_route:
            assert _is_model(route.response_model), f"{where}: no pydantic response_model"
        else:
            assert route.response_model is None, f"{where}: a model on a non-JSON route"


def test_openapi_documents_the_responses(server: Server) -> None:
    spec = server.rest().request("GET", "/openapi.json")
    schemas = spec["components"]["schemas"]
    assert schemas["SessionState"]["enum"] == [s.value for s in SessionState]
    session = schemas["SessionStatus"]["properties"]
    assert session["state"] == {"$ref": "#/components/schemas/SessionState"}
    for nested in ("source", "sampler", "frames", "body", "model"):
        assert nested in session, nested
    assert "connections" in schemas["SourceStatus"]["properties"]

    def ok_schema(path: str, method: str = "get", code: str = "200") -> dict[str, Any]:
        content = spec["paths"][path][method]["responses"][code]["content"]
        schema: dict[str, Any] = content["application/json"]["schema"]
        return schema

    ref = "#/components/schemas/"
    assert ok_schema("/v1/sessions/{session_id}") == {"$ref": ref + "SessionStatus"}
    assert ok_schema("/v1/sessions", "post", "201") == {"$ref": ref + "SessionStatus"}
    assert ok_schema("/v1/status") == {"$ref": ref + "ServiceStatus"}
    assert ok_schema("/readyz", code="503") == {"$ref": ref + "Readiness"}
    assert ok_schema("/v1/stats")["$ref"] == ref + "StatsView"
    metrics = spec["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    assert list(metrics) == ["text/plain"]


def test_fields_a_kind_lacks_stay_absent(server: Server) -> None:
    """The response models filter what the routes return: an ingest source's counters are
    there, a vmc output's points are absent (not null)."""
    rest = server.rest()
    sid = rest.create_session({"source": "ingest:"})["id"]
    try:
        status = rest.session(sid)
        assert status["state"] in {s.value for s in SessionState}
        assert status["source"]["connections"] == 0 and "rate_dropped" in status["source"]
        outputs = rest.request("PUT", f"/v1/sessions/{sid}/outputs", [{"kind": "vmc"}])
        assert outputs[0]["kind"] == "vmc" and "points" not in outputs[0]
        assert rest.session(sid)["outputs"] == outputs
    finally:
        rest.delete_session(sid)
