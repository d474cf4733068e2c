"""End to end against the REAL server (uvicorn subprocess): a recording replayed through the fake
HID hub, read by the real HID driver, streamed to JSON and binary clients."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest
from service_server import Server

from model.skeleton import JOINT_NAMES, PARENTS
from service.client import PoseStream, ServiceError
from service.models import shipped_checkpoint
from service.wire import FrameFlag

CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"


async def _collect(url: str, n: int, **opts: object) -> tuple[PoseStream, list]:
    frames = []
    async with PoseStream(url, **opts) as stream:  # type: ignore[arg-type]
        async for f in stream:
            frames.append(f)
            if len(frames) >= n:
                break
    return stream, frames


def _replay_session(server: Server, recording: Path, **extra: object) -> str:
    body = {"source": f"replay+hid:{recording}?loop=1", "scene": "simple_room", **extra}
    return str(server.rest().create_session(body)["id"])


def test_stream_to_json_and_binary_clients(server: Server, walk_recording: Path) -> None:
    # The fixture's `--untrained` applies only while no checkpoint is shipped.
    untrained = shipped_checkpoint(CHECKPOINTS) is None
    sid = _replay_session(server, walk_recording)
    url = server.rest().ws_url(sid)

    async def main() -> tuple:
        return await asyncio.gather(
            _collect(url, 95, format="json", rotation="quat", positions=True),
            _collect(url, 95, format="binary", rotation="rot6d", positions=True),
        )

    (js, jframes), (bs, bframes) = asyncio.run(main())
    for stream, frames, k in ((js, jframes, 4), (bs, bframes, 6)):
        hello = stream.hello
        assert hello is not None
        assert hello["protocol"] == "s2stream.pose" and hello["version"] == 1
        assert hello["skeleton"]["joint_names"] == list(JOINT_NAMES)
        assert hello["skeleton"]["parents"] == list(PARENTS)
        assert np.asarray(hello["skeleton"]["rest_positions"]).shape == (22, 3)
        assert hello["fps"] == 30.0 and hello["untrained"] is untrained
        assert len(frames) >= 90
        seqs = [f.seq for f in frames]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        for f in frames:
            assert f.rotations.shape == (22, k) and f.joints is not None
            assert np.isfinite(f.rotations).all() and np.isfinite(f.joints).all()
            assert bool(f.flags & FrameFlag.UNTRAINED) is untrained
            assert 0 < f.t_capture_ns <= f.t_assembled_ns <= f.t_model_start_ns
            assert f.t_model_start_ns <= f.t_model_end_ns <= f.t_publish_ns
        # Quaternions are unit; the body stands where the replayed head is (root placed by it).
        if k == 4:
            np.testing.assert_allclose(np.linalg.norm(frames[0].rotations, axis=1), 1, atol=1e-4)
    info = server.rest().session(sid)
    assert info["state"] == "live" and info["untrained"] is untrained
    assert info["source"]["errors"]["crc"] == 0 and info["source"]["samples"] > 0
    server.rest().delete_session(sid)


# A validation clip of the shipped model (never trained on) with arm motion the trackers carry:
# a body at rest, which is what random weights give, is far from it.
E2E_CLIP = "mocap/bandai-namco-2/bvh/dataset-2_raise-up-both-hands_normal_017.bvh.gz"


def test_streamed_body_matches_the_recordings_ground_truth(
    tmp_path: Path, shared_data: Path
) -> None:
    """MPJPE of the streamed body against the mocap it was recorded from (a Bandai validation
    clip), below 1.5 × the shipped model card's validation MPJPE; a server with random weights
    is run on the same replay and must stay above that bound."""
    ckpt = shipped_checkpoint(CHECKPOINTS)
    if ckpt is None:
        pytest.skip(
            "no checkpoint shipped in checkpoints/ yet: the MPJPE bound needs its model card"
        )
    bound_mm = 1.5 * _validation_mpjpe_mm(ckpt)
    from service_recording import make_recording

    recording = make_recording(tmp_path / "clip.mcap", shared_data / E2E_CLIP)
    trained = _streamed_mpjpe_mm(tmp_path / "trained", recording, "--checkpoint", str(ckpt))
    # --untrained falls back to random weights only where no checkpoint is shipped
    untrained = _streamed_mpjpe_mm(tmp_path / "untrained", recording, "--untrained", empty=True)
    print(f"streamed MPJPE {trained:.1f} mm, random weights {untrained:.1f}, bound {bound_mm:.1f}")
    assert trained < bound_mm < untrained


def _streamed_mpjpe_mm(tmp: Path, recording: Path, *server_args: str, empty: bool = False) -> float:
    from service_recording import ground_truth_joints
    from service_server import start_server

    (tmp / "no-checkpoints").mkdir(parents=True)
    env = {"S2STREAM_CHECKPOINT_DIR": str(tmp / "no-checkpoints")} if empty else None
    srv = start_server(tmp, *server_args, env=env)
    try:
        body = {"source": f"replay+hid:{recording}?loop=1", "scene": "floor"}
        sid = srv.rest().create_session(body)["id"]
        _, frames = asyncio.run(_collect(srv.rest().ws_url(sid), 90, positions=True))
    finally:
        srv.stop()
    gt = ground_truth_joints(recording)
    pred = np.stack([f.joints for f in frames])
    # Time alignment: the root is placed by the tracked head, so each streamed frame belongs to
    # the ground-truth frame whose head is nearest (the replay loops; its clock is live).
    head = JOINT_NAMES.index("head")
    nearest = np.linalg.norm(gt[None, :, head] - pred[:, None, head], axis=-1).argmin(axis=1)
    return float(1000 * np.linalg.norm(gt[nearest] - pred, axis=-1).mean())


def _validation_mpjpe_mm(ckpt: Path) -> float:
    """From the model card beside the checkpoint (NAME.json), else the checkpoint's metadata."""
    card = ckpt.with_suffix(".json")
    if card.is_file():
        data = json.loads(card.read_text())
    else:
        from model.checkpoint import load_checkpoint

        data = load_checkpoint(ckpt)[1].get("meta", {})
    try:
        return float(data["validation"]["mpjpe_mm"])
    except (KeyError, TypeError, ValueError):
        pytest.fail(f"{ckpt}: no validation.mpjpe_mm in its model card or metadata")


def test_bad_session_requests(server: Server) -> None:
    rest = server.rest()
    with pytest.raises(ServiceError) as bad_scheme:
        rest.create_session({"source": "bluetooth://tracker"})
    assert bad_scheme.value.status == 400
    assert (
        "accepted schemes" in bad_scheme.value.reason and "replay+hid:" in bad_scheme.value.reason
    )
    with pytest.raises(ServiceError) as missing:
        rest.request("POST", "/v1/sessions", {"scene": "floor"})
    assert missing.value.status == 422 and "source" in missing.value.reason
    with pytest.raises(ServiceError) as unknown_scene:
        rest.create_session({"source": "ingest:", "scene": "atlantis"})
    assert unknown_scene.value.status == 400 and "simple_room" in unknown_scene.value.reason
    with pytest.raises(ServiceError) as gone:
        rest.session("nope")
    assert gone.value.status == 404
