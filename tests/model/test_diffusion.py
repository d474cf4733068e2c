"""Diffusion: schedule, forward noising, Algorithm 1 with an oracle, inpainting, guidance, seeds."""

from __future__ import annotations

import itertools

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from model.config import DiffusionConfig
from model.diffusion import Diffusion, apply_guidance, make_betas, randn, respaced_steps


@pytest.mark.parametrize("schedule", ["cosine", "linear"])
def test_schedule_is_a_decreasing_signal_level(schedule: str) -> None:
    d = Diffusion(DiffusionConfig(schedule=schedule))  # type: ignore[arg-type]
    ab = d.alpha_bar
    assert ab.shape == (1000,) and (ab[1:] < ab[:-1]).all()
    assert ab[0] > 0.99 and ab[-1] < 0.01
    with pytest.raises(ValueError, match="schedule"):
        make_betas(10, "quadratic")


@given(st.integers(1, 400), st.integers(1, 50))
def test_respaced_steps_descend_from_t_start(t_start: int, steps: int) -> None:
    steps = min(steps, t_start)
    plan = respaced_steps(t_start, steps)
    assert len(plan) == steps and plan[0] == t_start
    assert all(a > b for a, b in itertools.pairwise(plan)) and plan[-1] >= 1


def test_q_sample_matches_the_closed_form() -> None:
    d = Diffusion(DiffusionConfig())
    x0, eps = torch.ones(2, 3, 4), torch.full((2, 3, 4), 2.0)
    t = torch.tensor([0, 999])
    xt = d.q_sample(x0, t, eps)
    ab = d.alpha_bar[t]
    torch.testing.assert_close(xt[:, 0, 0], ab.sqrt() + 2.0 * (1 - ab).sqrt())


def _oracle(x0: torch.Tensor):
    calls: list[int] = []

    def predict(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        calls.append(int(t[0]))
        return x0

    return predict, calls


def test_oracle_sampling_returns_the_target_in_k_steps() -> None:
    d = Diffusion(DiffusionConfig())
    x0 = torch.randn(2, 8, 6)
    predict, calls = _oracle(x0)
    g = torch.Generator().manual_seed(0)
    out = d.sample(predict, torch.zeros_like(x0), steps=5, t_start=300, generator=g)
    torch.testing.assert_close(out, x0)
    assert calls == [300, 240, 180, 120, 60]


def test_fixed_seed_fixed_result_and_known_frames_kept() -> None:
    d = Diffusion(DiffusionConfig())

    def predict(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return 0.5 * x_t  # depends on the noise, so seeds matter

    x_init = torch.randn(1, 10, 6)
    known = torch.randn(1, 10, 6)
    mask = torch.zeros(1, 10, dtype=torch.bool)
    mask[:, :4] = True

    def run(seed: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        return d.sample(
            predict, x_init, steps=4, t_start=200, known=known, known_mask=mask, generator=g
        )

    a, b, c = run(1), run(1), run(2)
    assert torch.equal(a, b) and not torch.equal(a, c)
    torch.testing.assert_close(a[:, :4], known[:, :4])
    with pytest.raises(ValueError, match="together"):
        d.sample(predict, x_init, steps=4, t_start=200, known=known)


def test_one_generator_per_row_makes_each_row_what_it_is_alone() -> None:
    d = Diffusion(DiffusionConfig())

    def predict(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return 0.5 * x_t  # row-wise, and depends on the noise

    x_init, known = torch.randn(2, 10, 6), torch.randn(2, 10, 6)
    mask = torch.zeros(2, 10, dtype=torch.bool)
    mask[0, :4] = True

    def gens(*seeds: int) -> list[torch.Generator]:
        return [torch.Generator().manual_seed(s) for s in seeds]

    both = d.sample(
        predict, x_init, steps=4, t_start=200, known=known, known_mask=mask, generator=gens(1, 2)
    )
    for i, seed in enumerate((1, 2)):
        row = slice(i, i + 1)
        alone = d.sample(
            predict,
            x_init[row],
            steps=4,
            t_start=200,
            known=known[row],
            known_mask=mask[row],
            generator=gens(seed),
        )
        assert torch.equal(both[row], alone)
    one = torch.Generator().manual_seed(1)
    assert torch.equal(randn((1, 3, 4), gens(1)), torch.randn(1, 3, 4, generator=one))
    with pytest.raises(ValueError, match="2 generators for a batch of 3"):
        randn((3, 4), gens(1, 2))


def test_inpainting_feeds_the_noised_known_frames_to_the_network() -> None:
    d = Diffusion(DiffusionConfig())
    known = torch.full((1, 6, 2), 5.0)
    mask = torch.tensor([[True, True, False, False, False, False]])
    seen: list[torch.Tensor] = []

    def predict(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        seen.append(x_t.clone())
        return torch.zeros_like(x_t)

    d.sample(predict, torch.zeros(1, 6, 2), steps=3, t_start=30, known=known, known_mask=mask)
    # At low noise the kept frames carry their value (√ᾱ·5 plus small noise); the rest do not.
    last = seen[-1]
    assert (last[:, :2] > 3.0).all() and (last[:, 2:].abs() < 3.0).all()


def test_guidance_steps_against_the_gradient() -> None:
    x0 = torch.tensor([[1.0, -2.0, 3.0]])
    out = apply_guidance(x0, lambda x: 0.5 * x.square().sum(), eta=0.1)
    torch.testing.assert_close(out, 0.9 * x0)
    same = apply_guidance(x0, lambda x: torch.zeros(()), eta=1.0)  # no graph: unchanged
    torch.testing.assert_close(same, x0)


def test_focused_timesteps_fall_in_the_jump_start_range() -> None:
    d = Diffusion(DiffusionConfig())
    g = torch.Generator().manual_seed(0)
    plain = d.sample_t(500, torch.Generator().manual_seed(1))
    assert torch.equal(plain, d.sample_t(500, torch.Generator().manual_seed(1), 0.0, 200))
    all_low = d.sample_t(2000, g, 1.0, 200)
    assert int(all_low.max()) <= 200 and int(all_low.min()) >= 0
    half = d.sample_t(4000, g, 0.5, 200)
    # half focused plus a fifth of the uniform rest: 0.5 + 0.5 * 201/1000 ≈ 0.60 of 4000
    assert 2200 < int((half <= 200).sum()) < 2600 and int(half.max()) > 900


def test_without_noise_init_the_first_step_sees_x_init_itself() -> None:
    d = Diffusion(DiffusionConfig())
    x_init = torch.randn(2, 8, 6)
    seen: list[torch.Tensor] = []

    def predict(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        seen.append(x_t)
        return x_t

    g = torch.Generator().manual_seed(0)
    d.sample(predict, x_init, steps=1, t_start=40, generator=g, noise_init=False)
    d.sample(predict, x_init, steps=1, t_start=40, generator=g)  # default: noised to t_start
    assert torch.equal(seen[0], x_init) and not torch.allclose(seen[1], x_init, atol=1e-2)
