"""The deployment files: docker-compose.yml validates with Debian's docker-compose (no engine is
needed for `config`) in a fresh clone, with no deploy/.env, with and without its `ray` profile;
its secrets come from the environment and each container refuses to start without its own; the
`ray` profile's gateway runs the Ray backend against the profile's head, from an image built with
an extra the package has; Prometheus scrapes the service's /metrics with the admin token, and the
Grafana dashboard queries only metrics the service exports, through the provisioned data source.
Nothing is built or started here."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

from service.auth import check_bind
from service.core.config import Settings

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
DEFAULT_SERVICES = {"s2stream", "prometheus", "grafana"}
RAY_SERVICES = {"ray-head", "ray-worker", "s2stream-ray"}
RAY = ("--profile", "ray")


def _compose() -> str:
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose is missing (apt-get install -y docker-compose; .ci/run has it)")
    return exe


def _checkout(tmp_path: Path) -> Path:
    """The compose file and deploy/ as a fresh clone has them: no deploy/.env."""
    shutil.copy(REPO / "docker-compose.yml", tmp_path / "docker-compose.yml")
    shutil.copytree(DEPLOY, tmp_path / "deploy", ignore=shutil.ignore_patterns(".env"))
    return tmp_path


def _config(work: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    """`docker-compose [extra] -f docker-compose.yml config`, blind to the caller's secrets."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("S2STREAM_", "GF_"))}
    return subprocess.run(
        [_compose(), *extra, "-f", "docker-compose.yml", "config"],
        cwd=work, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip


def test_compose_file_validates_without_an_env_file(tmp_path: Path) -> None:
    work = _checkout(tmp_path)
    assert not (work / "deploy" / ".env").exists()
    quiet = subprocess.run(
        [_compose(), "-f", "docker-compose.yml", "config", "-q"],
        cwd=work, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert quiet.returncode == 0, quiet.stderr
    full = _config(work)
    assert full.returncode == 0, full.stderr
    svc = yaml.safe_load(full.stdout)["services"]
    assert set(svc) == DEFAULT_SERVICES | RAY_SERVICES  # 1.29's `config` lists every profile's
    assert _started(svc, ()) == DEFAULT_SERVICES
    env = svc["s2stream"]["environment"]
    # Secrets are passed through, never written in the file: unset here, so unset in the container.
    assert env["S2STREAM_ADMIN_TOKEN"] is None and env["S2STREAM_SUBSCRIBE_TOKEN"] is None
    assert svc["grafana"]["environment"]["GF_SECURITY_ADMIN_PASSWORD"] is None
    assert env["S2STREAM_LOG_JSON"] == "true"
    assert "0.0.0.0" in svc["s2stream"]["command"]
    assert svc["s2stream"]["build"]["dockerfile"] == "deploy/Dockerfile"
    assert all("env_file" not in s for s in svc.values())


def _services(work: Path, *extra: str) -> dict[str, Any]:
    quiet = subprocess.run(
        [_compose(), *extra, "-f", "docker-compose.yml", "config", "-q"],
        cwd=work, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert quiet.returncode == 0, quiet.stderr
    full = _config(work, *extra)
    assert full.returncode == 0, full.stderr
    services: dict[str, Any] = yaml.safe_load(full.stdout)["services"]
    return services


def _started(services: dict[str, Any], profiles: tuple[str, ...]) -> set[str]:
    """The services `up` starts with these profiles: those with no `profiles`, and those naming
    one of them (how Compose enables services; 1.29's `config` does not filter by it)."""
    return {
        name
        for name, s in services.items()
        if not s.get("profiles") or set(s["profiles"]) & set(profiles)
    }


def _published(port: dict[str, Any] | str) -> tuple[str, str, str]:
    """(host address, host port, container port) of one entry of a service's normalised `ports`
    (1.29 writes a mapping, or a string where a host address is given)."""
    if isinstance(port, dict):
        return str(port.get("host_ip", "")), str(port["published"]), str(port["target"])
    parts = port.split("/")[0].split(":")
    return (parts[0] if len(parts) == 3 else ""), parts[-2], parts[-1]


def _shell(service: dict[str, Any]) -> str:
    """The shell line a service runs (`/bin/sh -c LINE`), as the shell sees it."""
    assert service["entrypoint"] == ["/bin/sh", "-c"]
    (line,) = service["command"]
    return str(line).replace("$$", "$")


def test_the_ray_profile_validates_and_its_gateway_uses_the_head(tmp_path: Path) -> None:
    work = _checkout(tmp_path)
    svc = _services(work, *RAY)
    assert _started(svc, ("ray",)) == DEFAULT_SERVICES | RAY_SERVICES
    assert all(svc[name]["profiles"] == ["ray"] for name in RAY_SERVICES)
    gateway, head, worker = svc["s2stream-ray"], svc["ray-head"], svc["ray-worker"]
    env = gateway["environment"]
    assert env["S2STREAM_MODEL_BACKEND"] == "ray"
    assert env["S2STREAM_RAY_ADDRESS"] == "ray-head:6379"
    assert "ray start --head --port=6379 " in _shell(head) and "--block" in _shell(head)
    assert "ray start --address=ray-head:6379 " in _shell(worker) and "--block" in _shell(worker)
    # A driver given host:port needs a Ray node on its machine: the gateway joins, then serves.
    joins, serves = _shell(gateway).split(" && exec ")
    assert "ray start --address=ray-head:6379 --num-cpus=0 " in joins
    assert serves.startswith("s2stream serve --host 0.0.0.0 ")
    assert set(gateway["depends_on"]) == set(worker["depends_on"]) == {"ray-head"}
    # Every pass-through of the default service is passed through here too, still unset.
    default_env = svc["s2stream"]["environment"]
    passed = {k for k, v in default_env.items() if v is None}
    assert passed <= {k for k, v in env.items() if v is None}
    assert env["S2STREAM_LOG_JSON"] == default_env["S2STREAM_LOG_JSON"]
    for s in (gateway, head, worker):
        assert s["environment"]["RAY_AUTH_MODE"] == "token"
        assert s["environment"]["RAY_AUTH_TOKEN"] is None
    # Published ports: the gateway beside the default service, not on it; the dashboard.
    published = {name: {_published(p) for p in s.get("ports", [])} for name, s in svc.items()}
    assert published["s2stream-ray"] == {("", "8001", "8000")} and "--port 8000" in serves
    assert published["s2stream"] == {("", "8000", "8000")}
    # Ray's dashboard on the host's loopback only; no other Ray port leaves the compose network.
    assert published["ray-head"] == {("127.0.0.1", "8265", "8265")} and not published["ray-worker"]
    # One image, with the ray extra, and room for Ray's object store in /dev/shm.
    images = {s["image"] for s in (gateway, head, worker)}
    assert len(images) == 1 and images != {svc["s2stream"]["image"]}
    for s in (gateway, head, worker):
        assert s["build"]["dockerfile"] == "deploy/Dockerfile"
        assert "ray" in s["build"]["args"]["EXTRAS"].split(",")
        assert s["shm_size"]
    assert "EXTRAS" not in svc["s2stream"]["build"].get("args", {})


def test_the_dockerfile_installs_extras_the_package_has() -> None:
    dockerfile = (DEPLOY / "Dockerfile").read_text()
    default = re.search(r"^ARG EXTRAS=(\S+)$", dockerfile, re.M)
    assert default is not None and default.group(1) == "server"
    # Double quotes: in single quotes the shell would pass `${EXTRAS}` to pip as written.
    assert re.search(r'^RUN pip install -e "\.\[\$\{EXTRAS\}\]"', dockerfile, re.M)
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    known = set(project["optional-dependencies"])
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    asked = {default.group(1)}
    for s in compose["services"].values():
        asked |= set(s.get("build", {}).get("args", {}).get("EXTRAS", "server").split(","))
    # pip only warns about an extra a package lacks, and builds an image without it.
    assert asked <= known, f"extras {sorted(asked - known)} are not in pyproject.toml"


def test_an_env_file_supplies_the_secrets(tmp_path: Path) -> None:
    work = _checkout(tmp_path)
    shutil.copy(DEPLOY / ".env.example", work / "deploy" / ".env")
    full = _config(work, "--env-file", "deploy/.env")
    assert full.returncode == 0, full.stderr
    svc = yaml.safe_load(full.stdout)["services"]
    assert svc["s2stream"]["environment"]["S2STREAM_ADMIN_TOKEN"] == "change-me-admin-token"
    assert svc["prometheus"]["environment"]["S2STREAM_ADMIN_TOKEN"] == "change-me-admin-token"
    grafana = svc["grafana"]["environment"]
    assert grafana["GF_SECURITY_ADMIN_PASSWORD"] == "change-me-grafana-password"


@pytest.mark.parametrize(
    ("service", "secret"),
    [
        ("prometheus", "S2STREAM_ADMIN_TOKEN"),
        ("grafana", "GF_SECURITY_ADMIN_PASSWORD"),
        ("ray-head", "RAY_AUTH_TOKEN"),
        ("ray-worker", "RAY_AUTH_TOKEN"),
        ("s2stream-ray", "RAY_AUTH_TOKEN"),
    ],
)
def test_containers_refuse_to_start_without_their_secret(
    tmp_path: Path, service: str, secret: str
) -> None:
    full = _config(_checkout(tmp_path), *RAY)
    (command,) = yaml.safe_load(full.stdout)["services"][service]["command"]
    guard = command.replace("$$", "$").split(" && ")[0]  # the check before the real program
    env = {k: v for k, v in os.environ.items() if k != secret}
    refused = subprocess.run(["sh", "-c", guard], env=env, capture_output=True, text=True)
    assert refused.returncode != 0 and f"{secret} is not set" in refused.stderr
    given = subprocess.run(["sh", "-c", guard], env={**env, secret: "a-real-secret"})
    assert given.returncode == 0


def test_the_service_refuses_its_compose_bind_without_tokens(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for key in (
        "S2STREAM_CONFIG",
        *(f"S2STREAM_{r}_TOKEN" for r in ("INGEST", "SUBSCRIBE", "ADMIN")),
    ):
        monkeypatch.delenv(key, raising=False)
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    command = compose["services"]["s2stream"]["command"]
    ray_command = _shell(compose["services"]["s2stream-ray"]).split()
    for cmd in (command, ray_command):
        host = cmd[cmd.index("--host") + 1]
        with pytest.raises(ValueError, match="needs tokens"):
            check_bind(Settings(host=host))
        check_bind(Settings(host=host, admin_token="change-me-admin-token"))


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
