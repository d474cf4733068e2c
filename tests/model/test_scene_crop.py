"""A scene crop is a function of its recipe: a backend that holds the scene cuts, from the recipe
alone, exactly the crop the sampler would have cut, and the recipe's key names the crop."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from model.config import get_config
from model.s2fusion import S2Fusion
from model.sampler import StreamingSampler, materialize_crop
from model.scene import Scene
from model.scene_crop import CropSpec, crop_seed


def _scene() -> Scene:
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-4, 4, 4000), np.zeros(4000), rng.uniform(-4, 4, 4000)]
    box = rng.uniform([0.5, 0.0, 0.5], [1.0, 0.5, 1.0], (500, 3))
    return Scene(points=np.vstack([floor, box]).astype(np.float32), floor_height=0.0)


def _sampler(scene: Scene) -> StreamingSampler:
    torch.manual_seed(0)
    run = get_config("tiny")
    model = S2Fusion(run.model, run.sampler).eval()
    sampler = StreamingSampler(model, scene, seed=4, stride=1, guidance=True)
    pos = np.array([[0.0, 1.6, 0.0], [0.3, 1.0, 0.1], [-0.3, 1.0, 0.1]], np.float32)
    quat = np.tile(np.array([0.0, 0.0, 0.0, 1.0], np.float32), (3, 1))
    for k in range(12):
        sampler.add(pos + np.array([0.0, 0.0, 0.04 * k], np.float32), quat)
    return sampler


def test_a_crop_cut_from_its_recipe_is_the_crop_the_sampler_cuts() -> None:
    scene = _scene()
    here = _sampler(scene).prepare()
    recipe = _sampler(scene).prepare(cut_crop=False)
    assert here is not None and recipe is not None
    assert recipe.crop is None and recipe.points is None and recipe.crop_spec is not None
    assert recipe.crop_key == here.crop_key
    cut, world = materialize_crop(recipe, scene.points, get_config("tiny").model.scene)
    assert here.crop is not None and cut.crop is not None
    assert torch.equal(cut.crop, here.crop)
    assert here.points is not None and cut.points is not None  # guidance: in this window's frame
    assert torch.equal(cut.points, here.points)
    assert world.shape == (get_config("tiny").model.scene.n_points, 3)


def test_the_key_names_the_crop_by_what_decides_its_points() -> None:
    spec = _sampler(_scene()).prepare(cut_crop=False)
    assert spec is not None and spec.crop_spec is not None
    s = spec.crop_spec
    same = CropSpec(s.scene, s.heads.copy(), s.origin.copy(), s.seed, s.scale, s.ground, s.frame)
    assert same.key == s.key
    for other in (
        dataclasses.replace(s, seed=s.seed + 1),
        dataclasses.replace(s, scene="0" * 64),
        dataclasses.replace(s, heads=s.heads + 0.01),
        dataclasses.replace(s, scale=1.1),
    ):
        assert other.key != s.key
    assert crop_seed(4, 0) != crop_seed(4, 1) and crop_seed(4, 0) != crop_seed(5, 0)
