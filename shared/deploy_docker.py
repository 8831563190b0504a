"""``telepick deploy up|down|status``: deploy/compose.yml through the Docker SDK for Python.

The compose file stays the one description of the deployment (``docker compose`` runs it as it
is); this module reads it and does the same with the Docker Engine API, for machines that have an
engine but no compose plugin, and so that ``telepick`` can check what compose does not: that the
certificates exist and that the containers' user may read the keys.

What it understands of the compose format is what deploy/compose.yml uses: ``image``, ``build``
(context, dockerfile, args), ``command``, ``environment``, ``user``, ``group_add``, ``cap_drop``,
``security_opt``, ``init``, ``restart``, ``ports``, ``volumes`` (named and bind), file
``secrets``, ``devices``, ``healthcheck``, ``depends_on`` (with conditions), ``profiles``, YAML
anchors and merge keys, and ``${VAR}``, ``${VAR:-default}``, ``${VAR:?message}`` interpolation
from the environment and deploy/.env. Containers, the network and the volumes carry compose's
project labels, so ``docker compose ls`` sees them too.
"""

from __future__ import annotations

import argparse
import fnmatch
import io
import logging
import os
import re
import sys
import tarfile
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError, TelepickError

__all__ = [
    "DEFAULT_COMPOSE",
    "NO_ENGINE",
    "Plan",
    "ServicePlan",
    "build_context",
    "interpolate",
    "load_compose",
    "plan",
    "run_deploy",
]

log = logging.getLogger("telepick.deploy")

REPO = Path(__file__).resolve().parent.parent
DEFAULT_COMPOSE = REPO / "deploy" / "compose.yml"
DEFAULT_PROFILE = "sim"
# Docker Engine 20.10 and later; fixed so that making the client does not itself call the engine.
API_VERSION = "1.41"
PROJECT_LABEL = "com.docker.compose.project"
SERVICE_LABEL = "com.docker.compose.service"
NO_ENGINE = (
    "no Docker engine is reachable ({where}): start Docker (or set DOCKER_HOST), "
    "or run everything on this machine without containers: telepick up --secure"
)

_VARIABLE = re.compile(r"\$(?:\$|\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}|(?P<bare>[A-Za-z_][A-Za-z0-9_]*))")


def _say(text: str) -> None:
    sys.stdout.write(text + "\n")


def read_env_file(path: Path) -> dict[str, str]:
    """``KEY=VALUE`` lines of a compose ``.env`` file (comments and blanks skipped)."""
    values: dict[str, str] = {}
    if not path.is_file():
        return values
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#") or "=" not in line:
            continue
        key, _, value = line.partition("=")
        values[key.strip()] = value.strip().strip("'\"")
    return values


def interpolate(value: Any, env: Mapping[str, str]) -> Any:
    """Compose's ``${...}`` interpolation over every string of a loaded YAML document."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def replace(match: re.Match[str]) -> str:
        if match.group(0) == "$$":
            return "$"
        name = match.group("name") or match.group("bare")
        op, arg = match.group("op"), match.group("arg") or ""
        current = env.get(name)
        unset_or_empty = not current
        if op in (":-", "-"):
            return arg if (unset_or_empty if op == ":-" else current is None) else str(current)
        if op in (":?", "?"):
            if unset_or_empty if op == ":?" else current is None:
                raise ConfigError(f"{name}: {arg or 'variable not set'}")
        return current or ""

    return _VARIABLE.sub(replace, value)


def load_compose(path: Path, env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The compose file, anchors merged and variables interpolated (environment over .env)."""
    try:
        document = yaml.safe_load(path.read_text())
    except OSError as error:
        raise ConfigError(f"cannot read {path}: {error.strerror}") from error
    except yaml.YAMLError as error:
        raise ConfigError(f"{path} is not valid YAML: {error}") from error
    if not isinstance(document, dict) or not isinstance(document.get("services"), dict):
        raise ConfigError(f"{path} has no services")
    values = {**read_env_file(path.parent / ".env"), **(env if env is not None else os.environ)}
    document = {k: v for k, v in document.items() if not str(k).startswith("x-")}
    return interpolate(document, values)


def _duration_ns(value: str | int | float | None) -> int | None:
    """``"10s"``, ``"1m30s"``, ``"500ms"`` as nanoseconds (the Engine API's unit)."""
    if value is None:
        return None
    if isinstance(value, int | float):
        return int(value * 1e9)
    total = 0.0
    units = {"h": 3600.0, "m": 60.0, "s": 1.0, "ms": 1e-3, "us": 1e-6}
    parts = re.findall(r"(\d+(?:\.\d+)?)(ms|us|h|m|s)", value)
    if not parts:
        raise ConfigError(f"invalid duration {value!r}")
    for number, unit in parts:
        total += float(number) * units[unit]
    return int(total * 1e9)


def _depends(service: Mapping[str, Any]) -> dict[str, str]:
    depends = service.get("depends_on") or {}
    if isinstance(depends, list):
        return {name: "service_started" for name in depends}
    return {name: (spec or {}).get("condition", "service_started") for name, spec in depends.items()}


@dataclass
class ServicePlan:
    """One container to run: the compose service and what the Engine API needs for it."""

    name: str
    service: dict[str, Any]
    depends: dict[str, str] = field(default_factory=dict)

    @property
    def image(self) -> str:
        return str(self.service["image"])


@dataclass
class Plan:
    """The services of the active profiles in start order, and what they share."""

    project: str
    base_dir: Path
    services: list[ServicePlan]
    volumes: list[str]
    networks: list[str]
    secrets: dict[str, Path]


def plan(
    path: Path = DEFAULT_COMPOSE,
    *,
    profiles: Iterable[str] = (DEFAULT_PROFILE,),
    only: Iterable[str] = (),
    project: str = "telepick",
    env: Mapping[str, str] | None = None,
) -> Plan:
    """What ``up`` would start for ``profiles`` (or just ``only`` and what they depend on)."""
    compose = load_compose(path, env)
    services: dict[str, dict[str, Any]] = compose["services"]
    active = set(profiles)
    wanted = list(only)
    for name in wanted:
        if name not in services:
            raise ConfigError(f"no service {name!r} in {path}; there are {', '.join(services)}")
    if wanted:  # named services and, recursively, what they depend on (compose's rule)
        chosen: list[str] = []
        stack = list(wanted)
        while stack:
            name = stack.pop()
            if name not in chosen:
                chosen.append(name)
                stack.extend(_depends(services[name]))
    else:
        chosen = [n for n, s in services.items() if not s.get("profiles") or active & set(s["profiles"])]
    order: list[str] = []
    visiting: set[str] = set()

    def visit(name: str) -> None:
        if name in order:
            return
        if name in visiting:
            raise ConfigError(f"depends_on has a cycle through {name!r}")
        visiting.add(name)
        for dependency in _depends(services[name]):
            if dependency not in chosen:
                raise ConfigError(f"{name} depends on {dependency}, which profile(s) {sorted(active)} leave out")
            visit(dependency)
        visiting.discard(name)
        order.append(name)

    for name in chosen:
        visit(name)
    base = path.parent
    secrets = {
        name: (base / spec["file"]).resolve()
        for name, spec in (compose.get("secrets") or {}).items()
        if isinstance(spec, dict) and "file" in spec
    }
    return Plan(
        project=project,
        base_dir=base,
        services=[ServicePlan(n, services[n], _depends(services[n])) for n in order],
        volumes=list((compose.get("volumes") or {}).keys()),
        networks=list((compose.get("networks") or {"default": {}}).keys()),
        secrets=secrets,
    )


# -- the engine side --------------------------------------------------------------------------------
def _ignore_patterns(dockerfile: Path) -> list[tuple[bool, str]]:
    """``Dockerfile.dockerignore`` as (negated, pattern) pairs, in order (last match wins)."""
    ignore = dockerfile.with_name(dockerfile.name + ".dockerignore")
    patterns = []
    if ignore.is_file():
        for line in ignore.read_text().splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                patterns.append((line.startswith("!"), line.lstrip("!")))
    return patterns


def _excluded(relative: str, patterns: list[tuple[bool, str]]) -> bool:
    excluded = False
    for negated, pattern in patterns:
        if pattern == "**" or fnmatch.fnmatch(relative, pattern) or fnmatch.fnmatch(relative, pattern.rstrip("/*") + "/*"):
            excluded = not negated
    return excluded


def build_context(context: Path, dockerfile: str) -> io.BytesIO:
    """The build context as a tar, filtered by the Dockerfile's ``.dockerignore`` patterns."""
    patterns = _ignore_patterns(context / dockerfile)
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as tar:
        tar.add(context / dockerfile, arcname=dockerfile)
        for path in sorted(context.rglob("*")):
            relative = path.relative_to(context).as_posix()
            if path.is_file() and relative != dockerfile and not _excluded(relative, patterns):
                tar.add(path, arcname=relative)
    buffer.seek(0)
    return buffer


def _reachable(where: str) -> bool:
    """Whether anything accepts a connection at a ``unix://`` or ``tcp://`` Docker host.

    Checked with our own socket first: the SDK leaves its socket open when the connect fails.
    """
    import socket
    from urllib.parse import urlparse

    url = urlparse(where)
    try:
        if url.scheme in ("unix", "npipe", ""):
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
                probe.settimeout(2.0)
                probe.connect(url.path or where)
        else:
            with socket.create_connection((url.hostname or "localhost", url.port or 2375), timeout=2.0):
                pass
    except OSError:
        return False
    return True


def _engine() -> Any:
    """A Docker client that answered a ping; TelepickError with a plain message otherwise."""
    try:
        import docker
    except ModuleNotFoundError as error:
        raise ConfigError("telepick deploy needs the Docker SDK: pip install 'telepick[deploy]'") from error
    where = os.environ.get("DOCKER_HOST") or "unix:///var/run/docker.sock"
    if not _reachable(where):
        raise _NoEngine(NO_ENGINE.format(where=where))
    client = None
    try:
        client = docker.from_env(version=API_VERSION)
        client.ping()
    except Exception as error:  # DockerException, requests' connection errors, a non-Docker socket
        log.debug("docker: %s", error)
        if client is not None:
            client.close()
        raise _NoEngine(NO_ENGINE.format(where=where)) from error
    return client


class _NoEngine(TelepickError):
    """No Docker engine answered."""


def _labels(project: str, service: str | None = None) -> dict[str, str]:
    labels = {PROJECT_LABEL: project}
    if service:
        labels[SERVICE_LABEL] = service
    return labels


def _container_kwargs(plan_: Plan, item: ServicePlan) -> dict[str, Any]:
    from docker.types import Mount

    s = item.service
    mounts = []
    for volume in s.get("volumes") or []:
        source, target, *rest = str(volume).split(":")
        read_only = "ro" in rest
        if source.startswith((".", "/", "~")):
            host = (plan_.base_dir / Path(source).expanduser()).resolve()
            mounts.append(Mount(target, str(host), type="bind", read_only=read_only))
        else:
            mounts.append(Mount(target, f"{plan_.project}_{source}", type="volume", read_only=read_only))
    for secret in s.get("secrets") or []:
        spec = secret if isinstance(secret, dict) else {"source": secret}
        target = spec.get("target") or spec["source"]
        if spec["source"] not in plan_.secrets:
            raise ConfigError(f"{item.name}: unknown secret {spec['source']!r}")
        mounts.append(Mount(f"/run/secrets/{target}", str(plan_.secrets[spec["source"]]), type="bind", read_only=True))
    ports: dict[str, Any] = {}
    for port in s.get("ports") or []:
        *host, container = str(port).split(":")
        binding: Any = (host[0], int(host[1])) if len(host) == 2 else int(host[0]) if host else None
        ports[f"{container}/tcp"] = binding
    health = s.get("healthcheck")
    healthcheck = None
    if health:
        healthcheck = {
            "test": health["test"],
            "interval": _duration_ns(health.get("interval")),
            "timeout": _duration_ns(health.get("timeout")),
            "retries": health.get("retries"),
            "start_period": _duration_ns(health.get("start_period")),
        }
    restart = s.get("restart", "no")
    return {
        "image": item.image,
        "command": s.get("command"),
        "name": f"{plan_.project}-{item.name}-1",
        "environment": {k: str(v) for k, v in (s.get("environment") or {}).items()},
        "user": s.get("user"),
        "group_add": [str(g) for g in s.get("group_add") or []] or None,
        "cap_drop": s.get("cap_drop"),
        "security_opt": s.get("security_opt"),
        "init": s.get("init"),
        "restart_policy": {"Name": restart} if restart != "no" else None,
        "ports": ports or None,
        "mounts": mounts,
        "devices": [d if d.count(":") >= 2 else f"{d}:rwm" for d in s.get("devices") or []] or None,
        "healthcheck": healthcheck,
        "labels": _labels(plan_.project, item.name),
        "detach": True,
    }


def _ensure_image(client: Any, item: ServicePlan, base_dir: Path, *, build: bool, built: set[str]) -> None:
    from docker.errors import ImageNotFound

    spec = item.service.get("build")
    if item.image in built:
        return
    if spec and build:
        context = Path(spec.get("context", ".")) if isinstance(spec, dict) else Path(spec)
        context = (base_dir / context).resolve()
        dockerfile = spec.get("dockerfile", "Dockerfile") if isinstance(spec, dict) else "Dockerfile"
        log.info("building %s (this takes a while the first time)", item.image)
        client.images.build(
            fileobj=build_context(context, dockerfile),
            custom_context=True,
            encoding="gzip",
            dockerfile=dockerfile,
            tag=item.image,
            buildargs={k: str(v) for k, v in (spec.get("args") or {}).items()} if isinstance(spec, dict) else None,
            rm=True,
        )
    else:
        try:
            client.images.get(item.image)
        except ImageNotFound:
            log.info("pulling %s", item.image)
            repository, _, tag = item.image.rpartition(":")
            client.images.pull(repository, tag=tag)
    built.add(item.image)


def _state(container: Any) -> tuple[str, str]:
    container.reload()
    state = container.attrs.get("State", {})
    return state.get("Status", "?"), (state.get("Health") or {}).get("Status", "-")


def _wait(client: Any, plan_: Plan, name: str, condition: str, deadline: float) -> None:
    container = client.containers.get(f"{plan_.project}-{name}-1")
    while True:
        status, health = _state(container)
        if condition == "service_healthy" and health == "healthy":
            return
        if condition == "service_started" and status == "running":
            return
        if condition == "service_completed_successfully" and status == "exited":
            return
        if status in ("exited", "dead") and condition != "service_completed_successfully":
            raise TelepickError(f"{name} stopped ({status}); see: docker logs {container.name}")
        if time.monotonic() > deadline:
            raise TelepickError(f"{name} is not {condition.removeprefix('service_')} yet (health: {health})")
        time.sleep(1.0)


def _prepare_certs(certs: Path | None, env: dict[str, str]) -> Path:
    """The certificate directory: made (development CA) when absent; the keys' group for the
    containers' ``group_add``; a plain error when the containers' user could not read them."""
    from .certs import cert_paths, default_certs_dir, ensure_dev_certs

    directory = (certs or Path(env.get("TELEPICK_CERTS") or default_certs_dir())).expanduser().resolve()
    if ensure_dev_certs(directory, group_readable=True):
        log.warning("made development certificates in %s (not for the real cell)", directory)
    key = cert_paths(directory, "router").private_key
    mode = key.stat().st_mode
    if not mode & 0o040:
        raise ConfigError(
            f"the containers run as uid 10001 and read the keys through their group: chmod g+r {directory}/*.key "
            f"(keep ca.key private), or make them with: telepick certs DIR --group-readable"
        )
    env["TELEPICK_CERTS"] = str(directory)
    env["TELEPICK_CERTS_GID"] = str(key.stat().st_gid)
    return directory


def deploy_up(args: argparse.Namespace) -> int:
    """Build or pull, create the network and volumes, start in dependency order, wait."""
    client = _engine()
    env = dict(os.environ)
    certs = _prepare_certs(getattr(args, "certs", None), env)
    compose_path = args.file or DEFAULT_COMPOSE
    profiles = _profiles(args, compose_path)
    the_plan = plan(compose_path, profiles=profiles, project=args.project, env=env)
    extra = compose_path.parent / "compose.ursim.yml"
    if "ursim" in profiles and extra.is_file():
        extra_plan = plan(extra, profiles=profiles, project=args.project, env=env)
        the_plan.services += [s for s in extra_plan.services if s.name not in {x.name for x in the_plan.services}]
        the_plan.secrets.update(extra_plan.secrets)
        the_plan.volumes += [v for v in extra_plan.volumes if v not in the_plan.volumes]
    log.info("profile(s) %s with certificates from %s", ",".join(profiles), certs)
    network = f"{args.project}_bus"
    from docker.errors import NotFound

    try:
        client.networks.get(network)
    except NotFound:
        client.networks.create(network, driver="bridge", labels=_labels(args.project))
    for volume in the_plan.volumes:
        try:
            client.volumes.get(f"{args.project}_{volume}")
        except NotFound:
            client.volumes.create(f"{args.project}_{volume}", labels=_labels(args.project))
    built: set[str] = set()
    deadline = time.monotonic() + args.timeout
    for item in the_plan.services:
        _ensure_image(client, item, the_plan.base_dir, build=not args.no_build, built=built)
        for dependency, condition in item.depends.items():
            _wait(client, the_plan, dependency, condition, deadline)
        kwargs = _container_kwargs(the_plan, item)
        try:
            old = client.containers.get(kwargs["name"])
            old.remove(force=True)
        except NotFound:
            pass
        container = client.containers.create(**kwargs)
        client.networks.get("bridge").disconnect(container)
        client.networks.get(network).connect(container, aliases=[item.name])
        container.start()
        _say(f"started {item.name}")
    for item in the_plan.services:
        if item.service.get("healthcheck"):
            _wait(client, the_plan, item.name, "service_healthy", deadline)
    _say(f"{len(the_plan.services)} containers up and healthy ({','.join(profiles)})")
    return 0


def deploy_down(args: argparse.Namespace) -> int:
    """Stop and remove the project's containers and network (and volumes with ``--volumes``)."""
    client = _engine()
    label = f"{PROJECT_LABEL}={args.project}"
    for container in client.containers.list(all=True, filters={"label": label}):
        container.stop(timeout=10)
        container.remove()
        _say(f"removed {container.name}")
    for network in client.networks.list(filters={"label": label}):
        network.remove()
    if args.volumes:
        for volume in client.volumes.list(filters={"label": label}):
            volume.remove()
            _say(f"removed volume {volume.name}")
    return 0


def deploy_status(args: argparse.Namespace) -> int:
    """The project's containers, their state and health; exit 1 when one is not healthy."""
    client = _engine()
    containers = client.containers.list(all=True, filters={"label": f"{PROJECT_LABEL}={args.project}"})
    if not containers:
        _say(f"nothing of project {args.project} is running (telepick deploy up)")
        return 1
    bad = 0
    _say(f"{'service':<14} {'state':<10} {'health':<10} image")
    for container in sorted(containers, key=lambda c: c.name):
        status, health = _state(container)
        bad += status != "running" or health not in ("healthy", "-")
        _say(f"{container.labels.get(SERVICE_LABEL, container.name):<14} {status:<10} {health:<10} {container.attrs['Config']['Image']}")
    return 1 if bad else 0


def _profiles(args: argparse.Namespace, compose_path: Path) -> list[str]:
    value = args.profile or os.environ.get("COMPOSE_PROFILES") or read_env_file(compose_path.parent / ".env").get(
        "COMPOSE_PROFILES", DEFAULT_PROFILE
    )
    return [p.strip() for p in value.split(",") if p.strip()]


def run_deploy(args: argparse.Namespace) -> int:
    """Entry point of ``telepick deploy``; exit 3 (and a plain message) when there is no engine."""
    commands = {"up": deploy_up, "down": deploy_down, "status": deploy_status}
    try:
        return commands[args.deploy_command](args)
    except _NoEngine as error:
        sys.stderr.write(f"telepick deploy: {error}\n")
        return 3
