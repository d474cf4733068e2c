"""Runtimes for the window networks: the same condition, prior decoder and denoiser, run by eager
torch, `torch.compile`, ONNX Runtime or int8-quantised torch.

`make_nets(model, runtime)` builds a `WindowNets` that `S2Fusion.sample(..., nets=...)` routes its
network calls through; the diffusion loop, inpainting, noise and guidance stay in `S2Fusion`.

- "torch": the model's own eager modules (what `sample` runs without nets; same numbers).
- "compile": `torch.compile` (inductor, dynamic shapes) of tensor-only graph modules; warmed up
  here for batch 1 and batch >= 2, so no window waits for a compilation.
- "onnx": the graph modules exported once (dynamic batch, dynamic number of computed frames: one
  graph serves every `start`) and run by ONNX Runtime's CPU provider; the exports are cached as
  files keyed by the weights' sha256, so a restart loads them instead of exporting again.
- "int8": dynamic int8 quantisation of the prior's and the denoiser's linear layers, on a copy
  (the model itself is left as it is); an option, not exact.

Thread safety (the service calls one nets from two worker threads): every nets is built whole by
`make_nets` and holds no state that a call changes. Eager and int8 modules are only read; an ONNX
Runtime session supports concurrent `run` calls; the compiled graphs are compiled during the
warm-up here (dynamo compiles under its own lock should a later call need another graph).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib.util
import json
import logging
import os
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, overload

import torch
from torch import Tensor, nn

from model.baseline import Baseline
from model.checkpoint import weights_hash
from model.config import FEATURE_DIM, MOTION_DIM
from model.denoiser import Denoiser
from model.layers import frame_positions, zero_head
from model.prior import MotionPrior
from model.s2fusion import S2Fusion

if TYPE_CHECKING:
    import onnxruntime

log = logging.getLogger(__name__)

RUNTIMES = ("torch", "compile", "onnx", "int8")
ONNX_PACKAGES = ("onnxruntime", "onnx", "onnxscript")
# Part of every cached graph's key: bump it when the graph modules below change what they compute.
GRAPH_FORMAT = 1
# An export (or a cached file) is used only if it reproduces the torch graph this closely.
EXPORT_CHECK_ATOL = 1e-4


class WindowNets(Protocol):
    """The networks `S2Fusion.sample` calls, torch tensors in and out (CPU for onnx and int8)."""

    name: str  # the runtime, one of RUNTIMES

    def condition(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """Per-frame condition (B, N, C) and the normalised signal (B, N, 54) of (B, N, 54)."""
        ...

    def encode_scene(self, scene_points: Tensor | None) -> Tensor | None:
        """`S2Fusion.encode_scene`: (B, P, 3) → (B, out_dim), None without the scene."""
        ...

    def prior_decode(self, z: Tensor, cond: Tensor, start: int) -> Tensor:
        """`MotionPrior.decode`: motion (B, N, 132), zero before frame `start`."""
        ...

    def denoise(
        self,
        x_t: Tensor,
        t: Tensor,
        cond: Tensor,
        scene_feature: Tensor | None,
        mask: Tensor | None,
        start: int,
    ) -> Tensor:
        """`Denoiser.forward`: x̂₀ (B, N, 132), zero before frame `start`; mask (B, N) True on
        valid frames (None: all valid)."""
        ...


# --- eager torch (also the int8 runtime, over quantised copies) ---------------------------------


class TorchNets:
    """The model's eager modules; `prior` / `denoiser` replace the model's own (int8 copies)."""

    def __init__(
        self,
        model: S2Fusion,
        name: str = "torch",
        *,
        prior: MotionPrior | None = None,
        denoiser: Denoiser | None = None,
    ) -> None:
        self.name = name
        self.build_s = 0.0
        self._model = model
        self._prior = model.prior if prior is None else prior
        self._denoiser = model.denoiser if denoiser is None else denoiser

    def condition(self, features: Tensor) -> tuple[Tensor, Tensor]:
        return self._model.condition(features)

    def encode_scene(self, scene_points: Tensor | None) -> Tensor | None:
        return self._model.encode_scene(scene_points)

    def prior_decode(self, z: Tensor, cond: Tensor, start: int) -> Tensor:
        return self._prior.decode(z, cond, start)

    def denoise(
        self,
        x_t: Tensor,
        t: Tensor,
        cond: Tensor,
        scene_feature: Tensor | None,
        mask: Tensor | None,
        start: int,
    ) -> Tensor:
        return self._denoiser(x_t, t, cond, scene_feature, mask, start)


# --- tensor-only graphs (what onnx exports and compile compiles) --------------------------------


def _prenorm_layer(
    layer: nn.TransformerEncoderLayer, x: Tensor, pad: Tensor, rows: Tensor | None = None
) -> Tensor:
    """One pre-norm encoder layer in eval mode, its outputs for `rows` only (all when None): the
    layer's own modules, without the fused fast path (whose python-side checks break graphs)."""
    h = layer.norm1(x)
    q, base = (h, x) if rows is None else (h.index_select(1, rows), x.index_select(1, rows))
    y = base + layer.self_attn(q, h, h, key_padding_mask=pad, need_weights=False)[0]
    return y + layer.linear2(layer.activation(layer.linear1(layer.norm2(y))))


def _encode_rows(stack: nn.TransformerEncoder, x: Tensor, rows: Tensor, pad: Tensor) -> Tensor:
    """`model.layers.encode_tail` with the computed rows given as indices (M,): their number is a
    tensor dimension, so one traced graph serves every start."""
    *first, last = stack.layers
    for layer in first:
        x = _prenorm_layer(layer, x, pad)
    y = _prenorm_layer(last, x, pad, rows)
    return y if stack.norm is None else stack.norm(y)


def _check_prenorm(stack: nn.TransformerEncoder, where: str) -> None:
    for layer in stack.layers:
        if not layer.norm_first:
            raise ValueError(f"{where}: the graph runtimes support pre-norm encoder layers only")


class ConditionGraph(nn.Module):
    """`S2Fusion.condition` (with the PAE): features (B, N, 54) → (condition, normalised); the
    PAE's spectrum by its real DFT (graphs have no complex values)."""

    def __init__(self, model: S2Fusion) -> None:
        super().__init__()
        self.model = model

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        norm = self.model.normalize(features)
        periodic = self.model.pae.features(norm, real_dft=True)
        return torch.cat([norm, periodic], dim=-1), norm


class PriorDecodeGraph(nn.Module):
    """`MotionPrior.decode` for frames `rows` (M,) int64: (rows, z, cond) → (B, M, 132)."""

    def __init__(self, prior: MotionPrior) -> None:
        super().__init__()
        _check_prenorm(prior.decoder, "prior decoder")
        self.prior = prior

    def forward(self, rows: Tensor, z: Tensor, cond: Tensor) -> Tensor:
        p = self.prior
        b, n, _ = cond.shape
        tokens = p.dec_in(cond) + p.z_in(z)[:, None, :]
        tokens = tokens + frame_positions(n, tokens.shape[-1], tokens.device)
        no_pad = torch.zeros(b, n, dtype=torch.bool, device=cond.device)
        return p.out(_encode_rows(p.decoder, tokens, rows, no_pad))


class DenoiseGraph(nn.Module):
    """`Denoiser.forward` for frames `rows` (M,) int64, the mask always given (valid (B, N) bool):
    (rows, x_t, t, cond, valid[, scene]) → (B, M, 132)."""

    def __init__(self, denoiser: Denoiser) -> None:
        super().__init__()
        _check_prenorm(denoiser.encoder, "denoiser")
        self.denoiser = denoiser

    def forward(
        self,
        rows: Tensor,
        x_t: Tensor,
        t: Tensor,
        cond: Tensor,
        valid: Tensor,
        scene: Tensor | None = None,
    ) -> Tensor:
        d = self.denoiser
        b = x_t.shape[0]
        seq, n_extra = d.tokens(x_t, t, cond, scene)
        pad = torch.cat([valid.new_ones(b, n_extra), valid], dim=1).logical_not()
        return d.out(_encode_rows(d.encoder, seq, rows + n_extra, pad))


Graph = Callable[..., Any]  # a graph module, its compiled form, or an ONNX Runtime session


class GraphNets:
    """WindowNets over tensor-only graphs: `start` becomes the rows computed, a missing mask an
    all-valid one, and the frames before `start` are zero-filled as the eager networks do."""

    def __init__(
        self,
        name: str,
        model: S2Fusion,
        condition: Graph | None,
        prior: Graph | None,
        denoise: Graph,
    ) -> None:
        self.name = name
        self.build_s = 0.0
        self.exported: tuple[str, ...] = ()  # graphs exported (not loaded from the cache) here
        self._model = model
        self._window = model.cfg.window
        self._condition, self._prior, self._denoise = condition, prior, denoise

    def _rows(self, start: int, like: Tensor) -> Tensor:
        if not 0 <= start < self._window:
            raise ValueError(f"start must be in [0, {self._window}), got {start}")
        return torch.arange(start, self._window, device=like.device)

    def condition(self, features: Tensor) -> tuple[Tensor, Tensor]:
        if self._condition is None:  # no PAE: the condition is the normalised signal itself
            return self._model.condition(features)
        cond, norm = self._condition(features)
        return cond, norm

    def encode_scene(self, scene_points: Tensor | None) -> Tensor | None:
        # Eager in every runtime: farthest point sampling is a sequential numpy loop and the
        # feature is cached per scene cell, so an exported encoder would buy nothing per window.
        return self._model.encode_scene(scene_points)

    def prior_decode(self, z: Tensor, cond: Tensor, start: int) -> Tensor:
        if self._prior is None:
            raise ValueError("this runtime was built without the prior's graph: nothing to decode")
        out: Tensor = self._prior(self._rows(start, cond), z, cond)
        return zero_head(out, start)

    def denoise(
        self,
        x_t: Tensor,
        t: Tensor,
        cond: Tensor,
        scene_feature: Tensor | None,
        mask: Tensor | None,
        start: int,
    ) -> Tensor:
        b, n, _ = x_t.shape
        valid = torch.ones(b, n, dtype=torch.bool, device=x_t.device) if mask is None else mask
        args = [self._rows(start, x_t), x_t, t, cond, valid]
        if scene_feature is not None:
            args.append(scene_feature)
        out: Tensor = self._denoise(*args)
        return zero_head(out, start)


def _graphs(model: S2Fusion) -> dict[str, nn.Module]:
    """The graph modules this model's sampling needs, by name."""
    graphs: dict[str, nn.Module] = {}
    if model.cfg.use_pae:
        graphs["condition"] = ConditionGraph(model)
    graphs["prior_decode"] = PriorDecodeGraph(model.prior)
    graphs["denoise"] = DenoiseGraph(model.denoiser)
    return graphs


def _example(model: S2Fusion, name: str, batch: int, rows: int) -> tuple[Tensor, ...]:
    """Inputs of graph `name` for `batch` windows computing their last `rows` frames: random
    values of the scale the networks see (the export check compares outputs on them), a padded
    first frame in row 0."""
    g = torch.Generator().manual_seed(0)
    n = model.cfg.window
    dev = model.offsets.device
    cond_dim = model.prior.dec_in.in_features
    if name == "condition":  # standardised to N(0, 1), as the training windows are
        noise = torch.randn(batch, n, FEATURE_DIM, generator=g).to(dev)
        return (model.feat_mean + model.feat_std * noise,)
    idx = torch.arange(n - rows, n, device=dev)
    cond = torch.randn(batch, n, cond_dim, generator=g).to(dev)
    if name == "prior_decode":
        z = torch.randn(batch, model.prior.latent_dim, generator=g).to(dev)
        return idx, z, cond
    x_t = torch.randn(batch, n, MOTION_DIM, generator=g).to(dev)
    t = torch.randint(0, model.diffusion.timesteps, (batch,), generator=g).to(dev)
    valid = torch.ones(batch, n, dtype=torch.bool, device=dev)
    valid[0, 0] = False
    out: tuple[Tensor, ...] = (idx, x_t, t, cond, valid)
    if model.denoiser.scene_in is not None:
        out += (torch.randn(batch, model.denoiser.scene_in.in_features, generator=g).to(dev),)
    return out


# --- ONNX Runtime --------------------------------------------------------------------------------


class OrtGraph:
    """One ONNX Runtime session called like the graph module (torch tensors in, out)."""

    def __init__(self, session: onnxruntime.InferenceSession) -> None:
        self.session = session
        self._inputs = [i.name for i in session.get_inputs()]

    def __call__(self, *args: Tensor) -> Any:
        if len(args) != len(self._inputs):
            raise ValueError(f"graph takes {self._inputs}, got {len(args)} inputs")
        pairs = zip(self._inputs, args, strict=True)
        feeds = {k: a.detach().cpu().contiguous().numpy() for k, a in pairs}
        outs = [torch.from_numpy(o) for o in self.session.run(None, feeds)]
        return outs[0] if len(outs) == 1 else tuple(outs)


def _onnx_missing() -> list[str]:
    return [p for p in ONNX_PACKAGES if importlib.util.find_spec(p) is None]


def _session(source: str | bytes, threads: int) -> onnxruntime.InferenceSession:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3  # errors only
    # Idle pool threads sleep instead of spinning: on a shared machine they would burn its cores.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(source, so, providers=["CPUExecutionProvider"])


def _dynamic_shapes(example: tuple[Tensor, ...], name: str, window: int) -> tuple[Any, ...]:
    from torch.export import Dim

    batch = Dim("batch", min=1, max=65536)
    if name == "condition":
        return ({0: batch},)
    rows = Dim("rows", min=1, max=window)
    return ({0: rows}, *({0: batch} for _ in example[1:]))


def _export(graph: nn.Module, example: tuple[Tensor, ...], name: str, window: int) -> bytes:
    """The graph as ONNX bytes (weights inside), batch and number of rows dynamic."""
    shapes = _dynamic_shapes(example, name, window)
    names = ("torch.onnx", "torch.export", "onnxscript", "onnx_ir")
    quiet = [logging.getLogger(n) for n in names]
    levels = [q.level for q in quiet]
    try:
        for q in quiet:  # the exporter reports every op it skips optimising, at warning level
            q.setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                graph,
                example,
                dynamo=True,
                dynamic_shapes=shapes,
                external_data=False,
                verbose=False,
            )
    finally:
        for q, level in zip(quiet, levels, strict=True):
            q.setLevel(level)
    if program is None:
        raise RuntimeError(f"ONNX export of {name} produced no program")
    blob: bytes = program.model_proto.SerializeToString()
    return blob


def _max_diff(got: Any, want: Any) -> float:
    gs = got if isinstance(got, tuple) else (got,)
    ws = want if isinstance(want, tuple) else (want,)
    return max(float((g - w).abs().max()) for g, w in zip(gs, ws, strict=True))


def _check_graph(graph: nn.Module, run: Graph, example: tuple[Tensor, ...]) -> float:
    with torch.no_grad():
        return _max_diff(run(*example), graph(*example))


def graph_key(model: S2Fusion, name: str) -> str:
    """The cache file name of graph `name`: the weights' sha256 (a checkpoint's own hash), then a
    digest of what else shapes the graph (config, graph format, torch and onnx versions)."""
    weights = weights_hash(model.state_dict())
    build = hashlib.sha256()
    for part in (
        json.dumps(dataclasses.asdict(model.cfg), sort_keys=True),
        f"{name}|{GRAPH_FORMAT}|torch {torch.__version__}",
        *(_version(p) for p in ONNX_PACKAGES),
    ):
        build.update(part.encode())
        build.update(b"\0")
    return f"{name}-{weights[:16]}-{build.hexdigest()[:12]}.onnx"


def _version(package: str) -> str:
    from importlib.metadata import version

    return f"{package} {version(package)}"


def _write_atomic(path: Path, blob: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _onnx_graph(
    model: S2Fusion, name: str, graph: nn.Module, threads: int, cache_dir: Path | None
) -> tuple[OrtGraph, bool]:
    """The graph's session, from the cache when a valid file is there; True when exported."""
    example = _example(model, name, batch=2, rows=3)  # not 1: the exporter specialises sizes 1
    path = None if cache_dir is None else cache_dir / graph_key(model, name)
    if path is not None and path.is_file():
        try:
            run = OrtGraph(_session(str(path), threads))
            diff = _check_graph(graph, run, example)
            if diff <= EXPORT_CHECK_ATOL:
                log.info("ONNX graph %s loaded from %s", name, path)
                return run, False
            log.warning("cached ONNX graph %s is off by %.2g: exporting again", path, diff)
        except Exception as exc:  # a truncated or foreign file: export it again
            log.warning("cached ONNX graph %s unreadable (%s): exporting again", path, exc)
    t0 = time.perf_counter()
    try:
        blob = _export(graph, example, name, model.cfg.window)
        run = OrtGraph(_session(blob, threads))
        diff = _check_graph(graph, run, example)
    except Exception as exc:  # an op the exporter or ONNX Runtime does not support, say
        raise ValueError(
            f"runtime 'onnx' could not export {name} ({type(exc).__name__}: {exc}); "
            "use runtime 'torch'"
        ) from exc
    if diff > EXPORT_CHECK_ATOL:
        raise ValueError(
            f"runtime 'onnx': the exported {name} differs from torch by {diff:.2g}; "
            "use runtime 'torch'"
        )
    if path is not None:
        _write_atomic(path, blob)
    log.info(
        "ONNX export of %s took %.1f s (%s)",
        name,
        time.perf_counter() - t0,
        "not cached" if path is None else f"cached as {path}",
    )
    return run, True


def _onnx_nets(model: S2Fusion, threads: int, cache_dir: Path | None) -> GraphNets:
    missing = _onnx_missing()
    if missing:
        raise ValueError(
            f"runtime 'onnx' needs the packages {missing}: pip install 's2stream[server]' "
            "(or choose runtime 'torch')"
        )
    if model.offsets.device.type != "cpu":
        raise ValueError("runtime 'onnx' runs on the CPU: move the model to the CPU or use 'torch'")
    if cache_dir is not None:
        cache_dir.mkdir(parents=True, exist_ok=True)
    runs: dict[str, OrtGraph] = {}
    exported = []
    for name, graph in _graphs(model).items():
        runs[name], fresh = _onnx_graph(model, name, graph, threads, cache_dir)
        if fresh:
            exported.append(name)
    nets = GraphNets(
        "onnx", model, runs.get("condition"), runs.get("prior_decode"), runs["denoise"]
    )
    nets.exported = tuple(exported)
    return nets


# --- torch.compile -------------------------------------------------------------------------------


class CompiledGraph:
    """A graph module under `torch.compile` (dynamic shapes, one graph without breaks).

    Dynamo specialises sizes 1: the batch gets a graph for 1 and one for >= 2 (both compiled by
    the warm-up), and a single computed row is computed as two (the previous row is dropped
    after), so that the rows need no graph of their own. Inputs created in inference mode are
    copied into ordinary tensors, so that `sample` under no_grad (guidance) and under
    inference_mode (no guidance) uses the same compiled graphs and gets ordinary tensors back.
    """

    def __init__(self, graph: nn.Module, has_rows: bool) -> None:
        self.graph = graph
        self._compiled = torch.compile(graph, dynamic=True, fullgraph=True)
        self._has_rows = has_rows

    def __call__(self, *args: Tensor) -> Any:
        pad = self._has_rows and args[0].numel() == 1
        if pad:
            args = (torch.cat([args[0] - 1, args[0]]), *args[1:])
        with torch.inference_mode(False), torch.no_grad():
            out = self._compiled(*(a.clone() if a.is_inference() else a for a in args))
        return out[:, 1:] if pad else out


def _compile_nets(model: S2Fusion) -> GraphNets:
    runs: dict[str, CompiledGraph] = {}
    for name, graph in _graphs(model).items():
        run = runs[name] = CompiledGraph(graph, has_rows=name != "condition")
        for batch in (1, 2):
            example = _example(model, name, batch, rows=2)
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DeprecationWarning)  # inductor's own imports
                    diff = _check_graph(graph, run, example)
            except Exception as exc:  # inductor needs a working C++ compiler, for one
                raise ValueError(
                    f"runtime 'compile' could not compile {name} ({type(exc).__name__}: {exc}); "
                    "use runtime 'torch'"
                ) from exc
            if diff > EXPORT_CHECK_ATOL:
                raise ValueError(
                    f"runtime 'compile': the compiled {name} differs from torch by {diff:.2g}; "
                    "use runtime 'torch'"
                )
    return GraphNets(
        "compile", model, runs.get("condition"), runs.get("prior_decode"), runs["denoise"]
    )


# --- int8 ----------------------------------------------------------------------------------------

Net = TypeVar("Net", bound=nn.Module)


def _quantised(net: Net) -> Net:
    """A copy of `net` with its nn.Linear layers dynamically quantised to int8 (weights int8,
    activations quantised per call); attention's own projections stay float."""
    from torch.ao.quantization import quantize_dynamic

    q = copy.deepcopy(net)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.ao.quantization's deprecation notice
        quantize_dynamic(q, {nn.Linear}, dtype=torch.qint8, inplace=True)
    for layer in q.modules():
        if isinstance(layer, nn.TransformerEncoderLayer):
            # Only the fused fast path reads this flag, and that path reads the linears' float
            # weights, which quantised linears do not have: the layer takes its plain path.
            layer.activation_relu_or_gelu = 0
    return q


def _int8_nets(model: S2Fusion) -> TorchNets:
    if model.offsets.device.type != "cpu":
        raise ValueError("runtime 'int8' runs on the CPU: move the model to the CPU or use 'torch'")
    engines: Sequence[str] = torch.backends.quantized.supported_engines
    if not any(e in engines for e in ("x86", "fbgemm", "qnnpack", "onednn")):
        raise ValueError(f"runtime 'int8': this torch has no quantised CPU engine ({engines})")
    return TorchNets(
        model, "int8", prior=_quantised(model.prior), denoiser=_quantised(model.denoiser)
    )


# --- entry point ---------------------------------------------------------------------------------


@overload
def make_nets(
    model: S2Fusion, runtime: str, *, threads: int = 1, cache_dir: Path | None = None
) -> WindowNets: ...


@overload
def make_nets(
    model: Baseline, runtime: str, *, threads: int = 1, cache_dir: Path | None = None
) -> None: ...


def make_nets(
    model: S2Fusion | Baseline,
    runtime: str,
    *,
    threads: int = 1,
    cache_dir: Path | None = None,
) -> WindowNets | None:
    """The window networks of `model` under `runtime` (one of RUNTIMES), ready to call.

    threads: ONNX Runtime's intra-op threads per session (the torch runtimes follow torch's
    process-wide `torch.set_num_threads`, which this leaves alone). cache_dir: where "onnx" keeps
    its exported graphs (None: export in memory, every time). A Baseline has no prior/denoiser to
    run otherwise: "torch" gives None (its own `sample`), any other runtime a ValueError. Build
    the nets after the weights are final: "onnx" and "int8" hold copies of them.
    """
    if runtime not in RUNTIMES:
        raise ValueError(f"unknown model runtime {runtime!r}; expected one of {RUNTIMES}")
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    if not isinstance(model, S2Fusion):
        if runtime == "torch":
            return None
        raise ValueError(
            f"runtime {runtime!r} needs an S2Fusion model (prior and denoiser); a "
            f"{type(model).__name__} runs only with runtime 'torch'"
        )
    if runtime != "torch" and model.training:
        raise ValueError(f"runtime {runtime!r} serves inference: call model.eval() first")
    t0 = time.perf_counter()
    nets: TorchNets | GraphNets
    if runtime == "torch":
        nets = TorchNets(model)
    elif runtime == "int8":
        nets = _int8_nets(model)
    elif runtime == "onnx":
        nets = _onnx_nets(model, threads, cache_dir)
    else:
        nets = _compile_nets(model)
    nets.build_s = time.perf_counter() - t0
    if runtime != "torch":
        log.info("model runtime %s ready in %.1f s", runtime, nets.build_s)
    return nets


__all__ = [
    "RUNTIMES",
    "ConditionGraph",
    "DenoiseGraph",
    "GraphNets",
    "PriorDecodeGraph",
    "TorchNets",
    "WindowNets",
    "graph_key",
    "make_nets",
]
