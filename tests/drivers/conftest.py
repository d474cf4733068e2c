"""Driver tests never see the developer's own profiles: the user profile folder is a temp dir."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(autouse=True)
def isolated_profile_dir(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> Path:
    folder = tmp_path_factory.mktemp("profiles")
    monkeypatch.setenv("S2STREAM_PROFILE_DIR", str(folder))
    return folder
