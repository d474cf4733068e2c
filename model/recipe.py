"""Recipes: how a shipped checkpoint was trained, as data (`recipes/<name>.py` hold them).

A recipe names a preset (`model.config`), the settings its run started with, the stages it went
through (each trains one part to a total step count, after writing its `train.*` / `sampler.*`
settings into the run's config, as the run did between resumes) and the sampling settings written
after training. `Recipe.config()` is the final run config, which the shipped file holds;
`run_recipe` replays the stages, at the recorded size or at a small one (`preset="tiny"` and
`steps`), through the same training loop as `s2stream train`.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from model.checkpoint import load_checkpoint, rewrite_config, run_config
from model.config import RunConfig, get_config, with_overrides
from model.dataset import WindowDataset
from model.train import LoopSettings, Part, train

Log = Callable[[str], None]
# (a stage's index among its part's stages, its recorded steps) → the steps to train to.
StepMap = Callable[[int, int], int]


@dataclass(frozen=True)
class InitFrom:
    """A run that starts from another recipe's run as it stood after its first `stages`
    stages, copying `parts` (`s2stream train --init-from`)."""

    recipe: str
    stages: int
    parts: tuple[Part, ...] = ("pae", "prior")


@dataclass(frozen=True)
class Stage:
    """Train `part` to `steps` steps in all, after writing `set` into the run's config."""

    part: Part
    steps: int
    set: tuple[str, ...] = ()
    snapshot_every: int = 0  # the weights every this many steps (the averaging candidates)


@dataclass(frozen=True)
class Recipe:
    name: str
    checkpoint: str  # the shipped file, under checkpoints/
    preset: str
    start: tuple[str, ...]  # the fresh run's settings over the preset
    stages: tuple[Stage, ...]
    final: tuple[str, ...] = ()  # sampler settings written into the file after training
    init_from: InitFrom | None = None
    notes: str = ""

    def __post_init__(self) -> None:
        later = [p for s in self.stages for p in s.set] + list(self.final)
        bad = [p for p in later if not p.startswith(("train.", "sampler."))]
        if bad:  # the weights fix the architecture once the run has begun
            raise ValueError(f"recipe {self.name}: {bad[0]!r} is set after the run began")

    @property
    def kind(self) -> str:
        return "baseline" if self.stages[0].part == "baseline" else "s2fusion"

    def config(self, preset: str | RunConfig | None = None) -> RunConfig:
        """The run config the recipe ends with (on `preset` instead of its own, if given: a
        preset's name or a config)."""
        cfg = with_overrides(_preset(preset or self.preset), self.start)
        for stage in self.stages:
            cfg = with_overrides(cfg, stage.set)
        return with_overrides(cfg, self.final)


def _preset(preset: str | RunConfig) -> RunConfig:
    return get_config(preset) if isinstance(preset, str) else preset


def names() -> list[str]:
    import recipes

    return sorted(m.name for m in pkgutil.iter_modules(recipes.__path__))


def load_recipe(name: str) -> Recipe:
    """`recipes/<name>.py`'s RECIPE."""
    if name not in names():
        raise ValueError(f"unknown recipe {name!r}; expected one of {names()}")
    recipe = importlib.import_module(f"recipes.{name}").RECIPE
    if not isinstance(recipe, Recipe):
        raise ValueError(f"recipes/{name}.py: RECIPE is not a Recipe")
    return recipe


@dataclass
class RecipeRun:
    """Where and how a recipe's stages run: the data, the output folder (one per recipe, the
    runs it starts from beside it), the preset to run at, and each stage's step count."""

    data: WindowDataset
    out: Path
    preset: str | RunConfig | None = None
    steps: StepMap | None = None
    loop: LoopSettings = field(default_factory=LoopSettings)
    seed: int = 0
    log: Log = field(default=lambda m: print(m, file=sys.stderr, flush=True))


def run_recipe(recipe: Recipe, how: RecipeRun) -> Path:
    """Replay the recipe's stages (and the run it starts from first); the checkpoint path."""
    out = how.out / recipe.name
    init = None
    if recipe.init_from is not None:
        src = load_recipe(recipe.init_from.recipe)
        partial = replace(src, name=f"{src.name}@{recipe.init_from.stages}",
                          stages=src.stages[: recipe.init_from.stages], final=())  # fmt: skip
        init = run_recipe(partial, how)
    fresh = with_overrides(_preset(how.preset or recipe.preset), recipe.start)
    seen: dict[str, int] = {}
    for stage in recipe.stages:
        index = seen[stage.part] = seen.get(stage.part, -1) + 1
        steps = stage.steps if how.steps is None else how.steps(index, stage.steps)
        how.log(f"[recipe {recipe.name}] {stage.part} to {steps} steps {' '.join(stage.set)}")
        ckpt = out / f"{recipe.kind}.pt"
        first = not ckpt.is_file()
        train(
            stage.part,
            how.data,
            with_overrides(fresh, stage.set) if first else fresh,
            out,
            resume=not first,
            seed=how.seed,
            steps=steps,
            loop=replace(how.loop, snapshot_every=stage.snapshot_every),
            log=how.log,
            init_from=init if first else None,
            init_parts=recipe.init_from.parts if recipe.init_from else ("pae", "prior"),
            overrides=stage.set,
        )
    path = out / f"{recipe.kind}.pt"
    if recipe.final:
        rewrite_config(path, with_overrides(run_config(load_checkpoint(path)[1]), recipe.final))
    return path
