"""The deployment files: docker-compose.yml validates with Debian's docker-compose (no engine is
needed for `config`), Prometheus scrapes the service's /metrics with the admin token, and the
Grafana dashboard queries only metrics the service exports, through the provisioned data source.
Nothing is built or started here."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"


def _compose() -> str:
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose is missing (apt-get install -y docker-compose; .ci/run has it)")
    return exe


def _copy_with_env(tmp_path: Path) -> Path:
    """The compose file and deploy/ with a deploy/.env made from the example (as a user does)."""
    shutil.copy(REPO / "docker-compose.yml", tmp_path / "docker-compose.yml")
    shutil.copytree(DEPLOY, tmp_path / "deploy", ignore=shutil.ignore_patterns(".env"))
    shutil.copy(DEPLOY / ".env.example", tmp_path / "deploy" / ".env")
    return tmp_path


def test_compose_file_validates(tmp_path: Path) -> None:
    exe = _compose()
    work = _copy_with_env(tmp_path)
    quiet = subprocess.run(
        [exe, "-f", "docker-compose.yml", "config", "-q"],
        cwd=work, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert quiet.returncode == 0, quiet.stderr
    full = subprocess.run(
        [exe, "-f", "docker-compose.yml", "config"],
        cwd=work, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert full.returncode == 0, full.stderr
    cfg = yaml.safe_load(full.stdout)
    svc = cfg["services"]
    assert set(svc) == {"s2stream", "prometheus", "grafana"}
    env = svc["s2stream"]["environment"]
    assert env["S2STREAM_ADMIN_TOKEN"] == "change-me-admin-token"  # injected from the env file
    assert env["S2STREAM_LOG_JSON"] == "true"
    assert "0.0.0.0" in svc["s2stream"]["command"]
    assert svc["s2stream"]["build"]["dockerfile"] == "deploy/Dockerfile"


def test_compose_missing_env_file_is_an_error(tmp_path: Path) -> None:
    exe = _compose()
    work = _copy_with_env(tmp_path)
    (work / "deploy" / ".env").unlink()
    r = subprocess.run(
        [exe, "-f", "docker-compose.yml", "config", "-q"],
        cwd=work, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode != 0 and ".env" in r.stderr


def test_prometheus_scrapes_metrics_with_the_admin_token() -> None:
    prom = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    (job,) = prom["scrape_configs"]
    assert job["metrics_path"] == "/metrics"
    assert job["authorization"]["credentials_file"] == "/prometheus/admin_token"
    assert job["static_configs"][0]["targets"] == ["s2stream:8000"]
    compose = (REPO / "docker-compose.yml").read_text()
    assert 'S2STREAM_ADMIN_TOKEN" > /prometheus/admin_token' in compose


def test_grafana_dashboard_uses_the_provisioned_source_and_exported_metrics() -> None:
    ds = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yml").read_text())
    uid = ds["datasources"][0]["uid"]
    dash = json.loads((DEPLOY / "grafana/dashboards/s2stream.json").read_text())
    exported = (REPO / "service" / "metrics.py").read_text()
    used: set[str] = set()
    for panel in dash["panels"]:
        assert panel["datasource"]["uid"] == uid
        for t in panel["targets"]:
            used |= set(re.findall(r"s2stream_[a-z_]+", t["expr"]))
    assert len(dash["panels"]) >= 10
    for name in used:
        base = re.sub(r"_(bucket|count|sum|total)$", "", name)
        assert f'"{base}"' in exported, f"the dashboard queries {name}, which is not exported"
    stages = "capture_to_assembled assembled_to_model_start model_start_to_model_end"
    assert all(s in exported for s in stages.split())
