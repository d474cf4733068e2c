"""Baseline regressor: shapes, known frames kept, and it learns a fixed mapping."""

from __future__ import annotations

import torch

from model.baseline import Baseline
from model.config import tiny
from tests.model.model_helpers import one_thread, random_batch  # noqa: F401


def test_shapes_and_known_frames() -> None:
    torch.manual_seed(0)
    run = tiny()
    model = Baseline(run.model, run.sampler).eval()
    x = torch.randn(2, 16, 54)
    assert model.predict(x).shape == (2, 16, 132)
    known = torch.randn(2, 16, 132)
    mask = torch.zeros(2, 16, dtype=torch.bool)
    mask[:, :3] = True
    out = model.sample(x, None, known, mask)
    torch.testing.assert_close(out[:, :3], known[:, :3])
    torch.testing.assert_close(out[:, 3:], model.predict(x)[:, 3:])
    assert not model.uses_scene and model.encode_scene(torch.zeros(2, 5, 3)) is None


def test_training_lowers_the_loss() -> None:
    torch.manual_seed(0)
    run = tiny()
    model = Baseline(run.model, run.sampler)
    batch = random_batch(model.cfg, b=4, scene=False)
    opt = torch.optim.AdamW(model.parameters(), 3e-3)
    first, logs = model.loss(batch, run.train)
    assert set(logs) == {"rec", "fk"}
    for _ in range(40):
        loss, _ = model.loss(batch, run.train)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.7 * float(first.detach())
