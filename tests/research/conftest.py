"""Shared by the window-probe tests: a tiny-config dataset over three copies of the CMU walk."""

from __future__ import annotations

import pytest

from model.config import get_config
from model.dataset import WindowDataset, build_cache
from tests.model.model_helpers import three_walk_clips


@pytest.fixture(scope="module")
def walk_windows(tmp_path_factory: pytest.TempPathFactory) -> WindowDataset:
    d = three_walk_clips(tmp_path_factory.mktemp("mocap"))
    cache = build_cache([d], tmp_path_factory.mktemp("cache"), log=lambda m: None)
    return WindowDataset(cache, get_config("tiny").model, val_fraction=0.34, seed=0, stride=4)
