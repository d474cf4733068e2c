"""Which checkpoint the service picks by default."""

from __future__ import annotations

from pathlib import Path

from service.models import shipped_checkpoint


def test_only_s2fusion_pt_is_the_shipped_model(tmp_path: Path) -> None:
    assert shipped_checkpoint(tmp_path / "missing") is None
    (tmp_path / "baseline.pt").write_bytes(b"x")  # the report's baseline is never served
    assert shipped_checkpoint(tmp_path) is None
    (tmp_path / "s2fusion.pt").write_bytes(b"x")
    (tmp_path / "zz-newer.pt").write_bytes(b"x")
    assert shipped_checkpoint(tmp_path) == tmp_path / "s2fusion.pt"
