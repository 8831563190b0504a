"""deploy/: the compose file, the image recipe and ``telepick deploy``, without a Docker engine.

``docker compose config`` runs too where the compose plugin exists; nothing is built or started.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest
import yaml

from telepick import deploy_docker
from telepick.certs import SERVICE_NAMES
from telepick.errors import ConfigError

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
COMPOSE = DEPLOY / "compose.yml"
ENV = {"TELEPICK_CERTS": "/certs"}
ROBOT_HOST = {"robot", "capture"}


def _names(profile: str) -> set[str]:
    return {s.name for s in deploy_docker.plan(COMPOSE, profiles=[profile], env=ENV).services}


def _raw() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_every_service_has_a_container_in_every_profile() -> None:
    for profile in ("sim", "ursim", "real"):
        chosen = deploy_docker.plan(COMPOSE, profiles=[profile], env=ENV).services
        played = {s.service["environment"]["TELEPICK_SERVICE"] for s in chosen if s.name != "router"}
        assert played == set(SERVICE_NAMES), profile
        assert chosen[0].name == "router"  # everything waits for the router


def test_profiles_pick_the_robot_and_camera() -> None:
    assert {"robot", "capture"} <= _names("sim") and not {"robot-real", "robot-ursim", "capture-real"} & _names("sim")
    assert {"robot-ursim", "capture"} <= _names("ursim") and "robot" not in _names("ursim")
    assert {"robot-real", "capture-real"} <= _names("real") and not {"robot", "capture"} & _names("real")
    assert (DEPLOY / ".env").read_text().count("COMPOSE_PROFILES=sim") == 1  # sim is the default


def test_health_checks_and_dependencies() -> None:
    the_plan = deploy_docker.plan(COMPOSE, profiles=["sim"], env=ENV)
    started: list[str] = []
    for item in the_plan.services:
        health = item.service["healthcheck"]["test"]
        if item.name != "router":
            assert health == ["CMD", "telepick", "-q", "health"], item.name
            assert item.depends["router"] == "service_healthy", item.name
        for dependency, condition in item.depends.items():
            assert condition == "service_healthy" and dependency in started, (item.name, dependency)
        started.append(item.name)


def test_images_pinned_non_root_and_secrets_from_the_host() -> None:
    raw = _raw()
    for name, service in raw["services"].items():
        image = service["image"]
        assert ":" in image and not image.endswith(":latest"), name
        assert service.get("user") == "10001:10001", name
    assert raw["services"]["router"]["image"] == "eclipse/zenoh:1.10.2"
    the_plan = deploy_docker.plan(COMPOSE, profiles=["real"], env=ENV)
    for item in the_plan.services:
        me = item.service["environment"].get("TELEPICK_SERVICE", "router")
        targets = {s["target"] for s in item.service["secrets"]}
        assert targets == {"ca.pem", f"{me}.pem", f"{me}.key"}, item.name  # its own key, no other
    assert the_plan.secrets["robot-key"] == Path("/certs/robot.key")
    dockerfile = (DEPLOY / "Dockerfile").read_text()
    assert "USER 10001" in dockerfile and "HEALTHCHECK" in dockerfile
    assert "FROM ${PYTHON_IMAGE}" in dockerfile and "ARG PYTHON_IMAGE=python:3.11.11-slim-bookworm" in dockerfile
    assert "--constraint deploy/constraints.txt" in dockerfile
    pins = [line for line in (DEPLOY / "constraints.txt").read_text().splitlines() if line and not line.startswith("#")]
    assert pins and all("==" in line for line in pins)
    assert any(line.startswith("eclipse-zenoh==1.10.2") for line in pins)


def test_certificates_are_required() -> None:
    with pytest.raises(ConfigError, match="TELEPICK_CERTS"):
        deploy_docker.plan(COMPOSE, env={})


def test_interpolation_follows_compose() -> None:
    env = {"SET": "x", "EMPTY": ""}
    assert deploy_docker.interpolate("${SET:-d}/${UNSET:-d}/${EMPTY:-d}/${EMPTY-d}/$$SET/$SET", env) == "x/d/d//$SET/x"
    with pytest.raises(ConfigError, match="needed"):
        deploy_docker.interpolate("${UNSET:?needed}", env)


def test_build_context_holds_only_what_the_image_needs() -> None:
    repo = DEPLOY.parent
    with tarfile.open(fileobj=deploy_docker.build_context(repo, "deploy/Dockerfile"), mode="r:gz") as tar:
        names = set(tar.getnames())
    assert {"deploy/Dockerfile", "pyproject.toml", "deploy/constraints.txt", "shared/cli.py"} <= names
    assert not any(n.startswith((".venv/", ".git/", "tests/")) or "/tests/" in n or n.endswith(".key") for n in names)


def test_two_hosts_is_a_subset_per_host() -> None:
    the_plan = deploy_docker.plan(COMPOSE, only=["robot-real", "capture-real"], env=ENV)
    assert {s.name for s in the_plan.services} == {"router", "robot-real", "capture-real"}
    router = _raw()["services"]["router"]
    assert "connect/endpoints:${TELEPICK_ROUTER_CONNECT:-[]}" in router["command"]


def test_without_an_engine_deploy_says_so(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("docker")
    monkeypatch.setenv("DOCKER_HOST", "unix:///nonexistent/docker.sock")
    args = argparse.Namespace(deploy_command="status", project="telepick", profile=None, file=None)
    assert deploy_docker.run_deploy(args) == 3
    assert "no Docker engine is reachable (unix:///nonexistent/docker.sock)" in capsys.readouterr().err


def _compose_plugin() -> bool:
    if shutil.which("docker") is None:
        return False
    return subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0


@pytest.mark.skipif(not _compose_plugin(), reason="no docker compose plugin on this machine")
@pytest.mark.parametrize("profile", ["sim", "ursim", "real"])
def test_docker_compose_accepts_the_file(profile: str, tmp_path: Path) -> None:
    result = subprocess.run(
        ["docker", "compose", "-f", str(COMPOSE), "--profile", profile, "config", "--quiet"],
        capture_output=True, text=True, env={"PATH": "/usr/bin:/usr/local/bin:/bin", "TELEPICK_CERTS": str(tmp_path)},
    )
    assert result.returncode == 0, result.stderr
