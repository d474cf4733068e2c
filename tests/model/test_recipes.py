"""Recipes (recipes/*.py): each shipped checkpoint's config is its recipe's final config, and the
stages run, at a tiny size, to a checkpoint holding that config."""

from __future__ import annotations

from pathlib import Path

import pytest

from model.checkpoint import load_checkpoint, run_config
from model.config import get_config, with_overrides
from model.dataset import WindowDataset
from model.recipe import Recipe, RecipeRun, Stage, load_recipe, names, run_recipe
from model.train import LoopSettings
from tests.model.model_helpers import two_walk_windows

REPO = Path(__file__).resolve().parents[2]
QUIET = LoopSettings(log_every=100, val_every=100, val_batches=1, ckpt_every=100, warmup=1)
# The tiny sizes with the realtime schedule's length, which the recipes' timesteps fit.
TINY = with_overrides(get_config("tiny"), ["model.diffusion.timesteps=1000"])


def test_every_shipped_checkpoint_has_a_recipe() -> None:
    shipped = {p.relative_to(REPO / "checkpoints").as_posix()
               for p in (REPO / "checkpoints").rglob("*.pt")}  # fmt: skip
    assert {load_recipe(n).checkpoint for n in names()} == shipped


@pytest.mark.parametrize("name", names())
def test_the_shipped_config_is_the_recipes_final_config(name: str) -> None:
    recipe = load_recipe(name)
    model, meta = load_checkpoint(REPO / "checkpoints" / recipe.checkpoint)
    assert run_config(meta) == recipe.config()
    assert model.kind == recipe.kind
    steps = {s.part: s.steps for s in recipe.stages}
    assert {p: meta["meta"]["steps"][p] for p in steps} == steps


def test_a_recipe_cannot_change_the_architecture_after_it_began() -> None:
    with pytest.raises(ValueError, match=r"model\.use_scene"):
        Recipe("x", "x.pt", "tiny", (), (Stage("pae", 2, ("model.use_scene=false",)),))


def test_an_unknown_recipe_names_the_known_ones() -> None:
    with pytest.raises(ValueError, match="s2fusion"):
        load_recipe("nope")


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> WindowDataset:
    return two_walk_windows(tmp_path_factory)


@pytest.mark.parametrize("name", names())
def test_the_stages_run_at_a_tiny_size(name: str, data: WindowDataset, tmp_path: Path) -> None:
    """Each part's k-th stage trains it to k + 1 steps; the run ends holding the recipe's final
    config on the tiny preset (every stage's settings and the final ones written in)."""
    recipe = load_recipe(name)
    logs: list[str] = []
    how = RecipeRun(data, tmp_path, preset=TINY, steps=lambda i, _: i + 1, loop=QUIET,
                    log=logs.append)  # fmt: skip
    path = run_recipe(recipe, how)
    _, meta = load_checkpoint(path)
    assert run_config(meta) == recipe.config(preset=TINY)
    last = {s.part: i + 1 for s in recipe.stages
            for i in [sum(t.part == s.part for t in recipe.stages) - 1]}  # fmt: skip
    assert {p: meta["meta"]["steps"][p] for p in last} == last
    assert sum("[recipe" in m for m in logs) >= len(recipe.stages)
