"""Service test fixtures: a test recording and a REAL server (uvicorn in a subprocess)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from service_recording import make_walk_recording
from service_server import Server, start_server


@pytest.fixture(scope="session")
def walk_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_walk_recording(tmp_path_factory.mktemp("rec") / "walk.mcap")


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = start_server(tmp_path_factory.mktemp("server"), "--untrained")
    yield srv
    srv.stop()
