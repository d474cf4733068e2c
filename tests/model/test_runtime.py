"""Window-network runtimes: exported/compiled graphs against eager torch, `S2Fusion.sample`
through each runtime, the ONNX export cache, two threads on one nets, bad requests."""

from __future__ import annotations

import dataclasses
import importlib.util
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import Tensor, nn

from model.baseline import Baseline
from model.config import PaeConfig, tiny
from model.pae import PeriodicAutoencoder
from model.runtime import RUNTIMES, GraphNets, WindowNets, graph_key, make_nets
from model.s2fusion import S2Fusion
from tests.model.model_helpers import one_thread  # noqa: F401

B_MAX = 4
INT8_TOL = 0.15  # int8 moved the tiny random model's motion by ~0.04 (rot6d units)


@pytest.fixture(scope="module")
def model() -> S2Fusion:
    torch.manual_seed(0)
    run = tiny()
    m = S2Fusion(run.model, run.sampler).eval()
    # Feature statistics away from (0, 1), as a trained model has them.
    m.set_feature_stats(torch.linspace(-1.0, 1.0, 54), torch.linspace(0.2, 2.0, 54))
    return m


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("onnx-cache")


@pytest.fixture(scope="module")
def onnx_nets(model: S2Fusion, cache: Path) -> WindowNets:
    return make_nets(model, "onnx", cache_dir=cache)


@dataclasses.dataclass
class Inputs:
    features: Tensor
    points: Tensor
    known: Tensor
    valid: Tensor  # (B, N) with padding on row 0's first frames


def inputs(model: S2Fusion, b: int, seed: int = 1) -> Inputs:
    g = torch.Generator().manual_seed(seed)
    n = model.cfg.window
    features = model.feat_mean + model.feat_std * torch.randn(b, n, 54, generator=g)
    valid = torch.ones(b, n, dtype=torch.bool)
    valid[0, :5] = False
    return Inputs(
        features=features,
        points=torch.randn(b, model.cfg.scene.n_points, 3, generator=g),
        known=torch.randn(b, n, 132, generator=g) * 0.5,
        valid=valid,
    )


def known_up_to(b: int, n: int, start: int) -> Tensor:
    mask = torch.zeros(b, n, dtype=torch.bool)
    mask[:, :start] = True
    return mask


def sample(
    model: S2Fusion, x: Inputs, start: int, nets: WindowNets | None, guidance: bool = False
) -> Tensor:
    b, n = x.valid.shape
    gens = [torch.Generator().manual_seed(10 + i) for i in range(b)]
    mode = torch.no_grad() if guidance else torch.inference_mode()
    with mode:
        return model.sample(
            x.features,
            x.points,
            x.known,
            known_up_to(b, n, start),
            gens,
            sampling=None if guidance else model.sampling.unguided(),
            valid=x.valid,
            nets=nets,
        )


def max_diff(a: Tensor, b: Tensor) -> float:
    return float((a - b).detach().abs().max())


# --- the graphs, one network at a time ------------------------------------------------------------


@pytest.mark.parametrize("b", [1, B_MAX])
@pytest.mark.parametrize("start", [0, 9, 15])  # 15: a single computed frame (stride 1)
@pytest.mark.parametrize("masked", [False, True])
def test_onnx_networks_match_torch(
    model: S2Fusion, onnx_nets: WindowNets, b: int, start: int, masked: bool
) -> None:
    x = inputs(model, b)
    g = torch.Generator().manual_seed(2)
    mask = x.valid if masked else None
    with torch.inference_mode():
        cond, norm = model.condition(x.features)
        got_cond, got_norm = onnx_nets.condition(x.features)
        assert max_diff(got_cond, cond) < 1e-4 and max_diff(got_norm, norm) < 1e-4
        z = torch.randn(b, model.prior.latent_dim, generator=g)
        want = model.prior.decode(z, cond, start)
        got = onnx_nets.prior_decode(z, cond, start)
        assert got.shape == want.shape and max_diff(got, want) < 1e-4
        assert not got[:, :start].any()  # frames before start left zero, as eager leaves them
        x_t = torch.randn(b, model.cfg.window, 132, generator=g)
        t = torch.full((b,), 7)
        scene = model.encode_scene(x.points)
        want = model.denoiser(x_t, t, cond, scene, mask, start)
        got = onnx_nets.denoise(x_t, t, cond, scene, mask, start)
        assert got.shape == want.shape and max_diff(got, want) < 1e-4
        if masked:  # the mask is used: without it row 0 differs
            unmasked = onnx_nets.denoise(x_t, t, cond, scene, None, start)
            assert max_diff(unmasked[0], got[0]) > 1e-3


# --- sample through each runtime ------------------------------------------------------------------


def test_torch_runtime_is_the_eager_path_bit_for_bit(model: S2Fusion) -> None:
    nets = make_nets(model, "torch")
    x = inputs(model, 3)
    for start, guidance in ((0, False), (11, False), (0, True)):
        want = sample(model, x, start, None, guidance)
        assert torch.equal(sample(model, x, start, nets, guidance), want)


@pytest.mark.parametrize("guidance", [False, True])
def test_onnx_sample_matches_torch(model: S2Fusion, onnx_nets: WindowNets, guidance: bool) -> None:
    x = inputs(model, 3)
    for start in (0, 6, 15):
        want = sample(model, x, start, None, guidance)
        assert max_diff(sample(model, x, start, onnx_nets, guidance), want) < 1e-4


def test_int8_is_close_to_torch_and_leaves_the_model_alone(model: S2Fusion) -> None:
    x = inputs(model, 3)
    want = sample(model, x, 6, None)
    nets = make_nets(model, "int8")
    diff = max_diff(sample(model, x, 6, nets), want)
    assert 0.0 < diff < INT8_TOL  # quantised (not the float model), and near it
    layer = model.denoiser.encoder.layers[0]
    assert type(layer.linear1) is nn.Linear and layer.activation_relu_or_gelu == 2
    assert torch.equal(sample(model, x, 6, None), want)
    assert max_diff(sample(model, x, 0, nets, guidance=True), sample(model, x, 0, None, True)) < (
        INT8_TOL
    )


# --- the export cache -----------------------------------------------------------------------------


def test_a_second_build_loads_the_cached_graphs(
    model: S2Fusion, onnx_nets: WindowNets, cache: Path
) -> None:
    assert isinstance(onnx_nets, GraphNets)
    assert set(onnx_nets.exported) == {"condition", "prior_decode", "denoise"}
    for b, start in ((1, 0), (2, 15), (3, 4)):  # one graph per network serves them all
        sample(model, inputs(model, b), start, onnx_nets)
    files = {p: p.stat().st_mtime_ns for p in cache.glob("*.onnx")}
    assert len(files) == 3
    again = make_nets(model, "onnx", cache_dir=cache)
    assert isinstance(again, GraphNets) and again.exported == ()
    assert {p: p.stat().st_mtime_ns for p in cache.glob("*.onnx")} == files
    x = inputs(model, 2)
    assert torch.equal(sample(model, x, 6, again), sample(model, x, 6, onnx_nets))


def test_cache_keys_follow_the_weights(model: S2Fusion) -> None:
    twin = S2Fusion(model.cfg, model.sampling).eval()
    twin.load_state_dict(model.state_dict())
    assert graph_key(twin, "denoise") == graph_key(model, "denoise")
    assert graph_key(model, "denoise") != graph_key(model, "prior_decode")
    with torch.no_grad():
        twin.denoiser.out.bias[0] += 1e-3
    assert graph_key(twin, "denoise") != graph_key(model, "denoise")


@pytest.mark.slow
def test_an_unreadable_cache_file_is_exported_again(model: S2Fusion, tmp_path: Path) -> None:
    path = tmp_path / graph_key(model, "condition")
    path.write_bytes(b"not an onnx graph")
    nets = make_nets(model, "onnx", cache_dir=tmp_path)
    assert isinstance(nets, GraphNets)
    assert set(nets.exported) == {"condition", "prior_decode", "denoise"}
    with torch.inference_mode():
        f = inputs(model, 2).features
        assert max_diff(nets.condition(f)[0], model.condition(f)[0]) < 1e-4


# --- threads --------------------------------------------------------------------------------------


def _concurrent(fn: Callable[[int], Tensor], calls: int = 24) -> list[Tensor]:
    with ThreadPoolExecutor(max_workers=2) as pool:
        return list(pool.map(fn, range(calls)))


@pytest.mark.parametrize("runtime", ["torch", "onnx", "int8"])
def test_two_threads_share_one_nets(model: S2Fusion, onnx_nets: WindowNets, runtime: str) -> None:
    nets = onnx_nets if runtime == "onnx" else make_nets(model, runtime)
    batches = [inputs(model, 1 + i % 3, seed=i) for i in range(4)]
    want = [sample(model, x, 3 * (i % 4), nets) for i, x in enumerate(batches)]

    def call(i: int) -> Tensor:
        return sample(model, batches[i % 4], 3 * (i % 4), nets)

    got = _concurrent(call)
    assert all(torch.equal(g, want[i % 4]) for i, g in enumerate(got))


# --- the PAE's real DFT ---------------------------------------------------------------------------


@pytest.mark.parametrize("window", [16, 120])
def test_pae_real_dft_matches_its_rfft_in_value_and_gradient(window: int) -> None:
    """The graphs' PAE spectrum (two matrix products) against the eager one (torch's rFFT)."""
    torch.manual_seed(0)
    pae = PeriodicAutoencoder(PaeConfig(channels=6, hidden=32, kernel=5), window, 30.0)
    x = torch.randn(8, window, 54).cumsum(1) * 0.2  # smooth, like tracker signals
    fft, dft = pae.params(x), pae.params(x, real_dft=True)
    for key in ("amplitude", "frequency", "offset", "phase"):
        got, want = getattr(dft, key), getattr(fft, key)
        assert max_diff(got, want) < 1e-5 * max(1.0, float(want.detach().abs().max())), key
    weights = list(pae.encoder.parameters())
    ours = torch.autograd.grad((dft.amplitude + dft.frequency + dft.offset).sum(), weights)
    ref = torch.autograd.grad((fft.amplitude + fft.frequency + fft.offset).sum(), weights)
    for g, r in zip(ours, ref, strict=True):
        assert max_diff(g, r) < 1e-4 * max(1.0, float(r.abs().max()))
    feats = pae.features(x, real_dft=True)
    assert max_diff(feats, pae.features(x)) < 1e-5 * max(1.0, float(feats.detach().abs().max()))


# --- bad requests ---------------------------------------------------------------------------------


def test_bad_requests_are_refused(model: S2Fusion, monkeypatch: pytest.MonkeyPatch) -> None:
    assert RUNTIMES == ("torch", "compile", "onnx", "int8")
    with pytest.raises(ValueError, match="unknown model runtime 'tensorrt'"):
        make_nets(model, "tensorrt")
    with pytest.raises(ValueError, match="threads"):
        make_nets(model, "onnx", threads=0)
    run = tiny()
    baseline = Baseline(run.model, run.sampler).eval()
    assert make_nets(baseline, "torch") is None
    for runtime in ("compile", "onnx", "int8"):
        with pytest.raises(ValueError, match=f"runtime '{runtime}'.*Baseline.*'torch'"):
            make_nets(baseline, runtime)
    training = S2Fusion(run.model, run.sampler).train()
    with pytest.raises(ValueError, match=r"runtime 'onnx'.*eval\(\)"):
        make_nets(training, "onnx")
    real_find_spec = importlib.util.find_spec

    def no_onnxruntime(name: str, *args: Any) -> Any:
        return None if name == "onnxruntime" else real_find_spec(name, *args)

    monkeypatch.setattr(importlib.util, "find_spec", no_onnxruntime)
    with pytest.raises(ValueError, match=r"runtime 'onnx' needs the packages \['onnxruntime'\]"):
        make_nets(model, "onnx")


# --- torch.compile --------------------------------------------------------------------------------


@pytest.mark.slow
def test_compiled_denoiser_matches_torch_for_every_batch_and_start(model: S2Fusion) -> None:
    """Denoiser only (no prior, no PAE): the compiled graphs' warm-up is minutes on two cores."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(model.cfg, use_pae=False)
    lean = S2Fusion(cfg, dataclasses.replace(model.sampling, use_prior=False)).eval()
    nets = make_nets(lean, "compile")
    for b, start in ((1, 15), (1, 0), (3, 15), (4, 6)):
        x = inputs(lean, b)
        assert max_diff(sample(lean, x, start, nets), sample(lean, x, start, None)) < 1e-4
    x = inputs(lean, 2)
    guided = sample(lean, x, 0, None, guidance=True)
    assert max_diff(sample(lean, x, 0, nets, guidance=True), guided) < 1e-4
    want = [sample(lean, x, 3 * (i % 4), None) for i in range(4)]
    got = _concurrent(lambda i: sample(lean, x, 3 * (i % 4), nets), calls=8)
    assert all(max_diff(g, want[i % 4]) < 1e-4 for i, g in enumerate(got))
