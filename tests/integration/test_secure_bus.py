"""The closed bus on loopback: a secure router from ``telepick certs`` and plain zenoh-python clients.

Every refusal is checked next to a delivery that does arrive over the same sessions, so that
"nothing arrived" means "the router dropped it", not "the link was down".
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from telepick import cli, keys
from telepick.certs import SERVICE_NAMES, cert_paths, common_name, write_certs
from telepick.config import BusSettings, TlsSettings, zenoh_config
from telepick.errors import BusError, ConfigError
from telepick.mcapfile import RecordingWriter
from telepick.router import open_router
from telepick.secure import render_router_json5

from .conftest import free_port

pytestmark = pytest.mark.integration

CELL = "c1"
SETTLE_S = 0.3  # time for declarations to reach the router and the other clients
DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("certs")
    # "intruder": a certificate from the right CA with a name the bus does not know.
    write_certs(directory, names=[*SERVICE_NAMES, "intruder"])
    return directory


@pytest.fixture(scope="module")
def endpoint(certs: Path) -> Iterator[str]:
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = open_router([endpoint], certs=certs)
    yield endpoint
    router.close()


class Client:
    """A plain zenoh-python session with one service's certificate, and what it received."""

    def __init__(self, endpoint: str, certs: Path, name: str) -> None:
        paths = cert_paths(certs, name)
        tls = TlsSettings(ca=paths.ca, certificate=paths.certificate, private_key=paths.private_key)
        self.session = zenoh.open(zenoh_config(BusSettings(connect=[endpoint], tls=tls)))
        self.received: list[tuple[str, bytes]] = []
        self.queries: list[str] = []
        self._lock = threading.Lock()
        self._keep: list[Any] = []

    def listen(self, key: str) -> None:
        def on_sample(sample: Any) -> None:
            with self._lock:
                self.received.append((str(sample.key_expr), sample.payload.to_bytes()))

        self._keep.append(self.session.declare_subscriber(key, on_sample))

    def serve(self, key: str, answer: bytes = b"done") -> None:
        def on_query(query: Any) -> None:
            with self._lock:
                self.queries.append(str(query.key_expr))
            query.reply(key, answer)

        self._keep.append(self.session.declare_queryable(key, on_query))

    def ask(self, selector: str) -> list[bytes]:
        return [r.ok.payload.to_bytes() for r in self.session.get(selector, timeout=1.0) if r.ok is not None]

    def got(self, key: str) -> list[bytes]:
        with self._lock:
            return [payload for k, payload in self.received if k == key]

    def close(self) -> None:
        self.session.close()


@pytest.fixture
def clients(endpoint: str, certs: Path) -> Iterator[Callable[[str], Client]]:
    opened: list[Client] = []

    def open_client(name: str) -> Client:
        opened.append(Client(endpoint, certs, name))
        return opened[-1]

    yield open_client
    for client in opened:
        client.close()


def _until(condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


@pytest.fixture
def robot(clients: Callable[[str], Client]) -> Client:
    """The robot's side: serves execute and gripper, listens to stop, gripper and its state."""
    robot = clients("robot")
    robot.serve(keys.robot_execute(CELL), b"executed")
    robot.serve(keys.robot_gripper(CELL), b"gripped")
    robot.listen(keys.robot_stop(CELL))
    robot.listen(keys.robot_gripper(CELL))
    robot.listen(keys.capture_rgbd(CELL, "*"))
    return robot


# -- who may connect -----------------------------------------------------------------------------
def test_client_without_certificate_is_refused(endpoint: str, certs: Path) -> None:
    # TLS that trusts the router but offers no client certificate.
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
    with pytest.raises(zenoh.ZError):
        zenoh.open(config)
    # Plain TCP to the same port does not speak TLS at all.
    with pytest.raises(BusError):
        from telepick.bus import ZenohBus

        ZenohBus.open(BusSettings(connect=[endpoint.replace("tls/", "tcp/")], tls=None))


def test_certificate_of_another_ca_is_refused(endpoint: str, tmp_path: Path) -> None:
    write_certs(tmp_path)  # same names, different CA
    paths = cert_paths(tmp_path, "planner")
    rogue = TlsSettings(ca=paths.ca, certificate=paths.certificate, private_key=paths.private_key)
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config(BusSettings(connect=[endpoint], tls=rogue)))


def test_secure_router_refuses_plain_endpoints(certs: Path) -> None:
    with pytest.raises(ConfigError, match="tls/"):
        open_router([f"tcp/127.0.0.1:{free_port()}"], certs=certs)


def test_certificates_carry_the_service_name(certs: Path) -> None:
    for name in (*SERVICE_NAMES, "router"):
        paths = cert_paths(certs, name)
        assert common_name(paths.certificate) == name
        assert paths.private_key.stat().st_mode & 0o077 == 0, f"{paths.private_key} is readable by others"


# -- who may command the robot -------------------------------------------------------------------
def test_capture_cannot_command_the_robot(clients: Callable[[str], Client], robot: Client) -> None:
    capture = clients("capture")
    time.sleep(SETTLE_S)
    stop, gripper, execute = keys.robot_stop(CELL), keys.robot_gripper(CELL), keys.robot_execute(CELL)
    # The direct way and the wildcard ways round a rule on the exact key.
    for key in (stop, gripper, f"telepick/{CELL}/robot/*", f"telepick/{CELL}/**", "telepick/**", "**"):
        capture.session.put(key, b"halt")
    for selector in (execute, gripper, f"telepick/{CELL}/robot/*", "telepick/**", "**"):
        assert capture.ask(selector) == [], selector
    # What capture may do arrives, over the same sessions.
    frames = keys.capture_rgbd(CELL, "wrist")
    capture.session.put(frames, b"frame")
    assert _until(lambda: robot.got(frames) == [b"frame"])
    assert robot.got(stop) == [] and robot.got(gripper) == []
    assert robot.queries == []


def test_planner_and_ui_can_command_the_robot(clients: Callable[[str], Client], robot: Client) -> None:
    planner, ui = clients("planner"), clients("ui")
    time.sleep(SETTLE_S)
    assert planner.ask(keys.robot_execute(CELL)) == [b"executed"]
    assert ui.ask(keys.robot_gripper(CELL)) == [b"gripped"]
    planner.session.put(keys.robot_stop(CELL), b"stop from planner")
    ui.session.put(keys.robot_stop(CELL), b"stop from ui")
    assert _until(lambda: len(robot.got(keys.robot_stop(CELL))) == 2)
    assert sorted(robot.got(keys.robot_stop(CELL))) == [b"stop from planner", b"stop from ui"]


def test_only_the_robot_speaks_for_the_robot(clients: Callable[[str], Client], robot: Client) -> None:
    planner, capture, fusion = clients("planner"), clients("capture"), clients("fusion")
    planner.listen(keys.robot_state(CELL))
    planner.listen(keys.sim_world(CELL))
    # A rogue robot/execute from fusion must not answer the planner's command.
    fusion.serve(keys.robot_execute(CELL), b"forged")
    time.sleep(SETTLE_S)
    capture.session.put(keys.robot_state(CELL), b"forged state")
    capture.session.put(keys.sim_world(CELL), b"forged world")
    robot.session.put(keys.robot_state(CELL), b"state")
    assert _until(lambda: planner.got(keys.robot_state(CELL)) == [b"state"])
    assert planner.ask(keys.robot_execute(CELL)) == [b"executed"]
    assert fusion.queries == []
    assert planner.got(keys.sim_world(CELL)) == []


def test_unknown_name_from_the_right_ca_can_do_nothing(clients: Callable[[str], Client], robot: Client) -> None:
    intruder = clients("intruder")
    capture = clients("capture")
    time.sleep(SETTLE_S)
    intruder.session.put(keys.robot_stop(CELL), b"halt")
    intruder.session.put(keys.capture_rgbd(CELL, "wrist"), b"fake frame")
    assert intruder.ask(keys.robot_execute(CELL)) == []
    capture.session.put(keys.capture_rgbd(CELL, "wrist"), b"frame")
    assert _until(lambda: robot.got(keys.capture_rgbd(CELL, "wrist")) == [b"frame"])
    assert robot.got(keys.robot_stop(CELL)) == []


def test_replayed_recording_cannot_inject_robot_commands(
    clients: Callable[[str], Client], robot: Client, endpoint: str, certs: Path, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ui = clients("ui")
    ui.listen(keys.robot_state(CELL))
    recording = tmp_path / "commands.mcap"
    writer = RecordingWriter(recording)
    frames = keys.capture_rgbd(CELL, "wrist")
    samples = [
        (keys.robot_stop(CELL), b"recorded stop"),
        (keys.robot_gripper(CELL), b"recorded grip"),
        (keys.robot_execute(CELL), b"recorded execute"),
        (keys.robot_state(CELL), b"recorded state"),
        (frames, b"recorded frame"),
    ]
    for index, (key, payload) in enumerate(samples):
        writer.write(key, payload, "zenoh/bytes", log_time_ns=1_000_000_000 + index * 1_000_000)
    writer.finish()
    time.sleep(SETTLE_S)
    # `telepick replay` as a user would run it, with the capture service's certificate.
    paths = cert_paths(certs, "capture")
    monkeypatch.setenv("TELEPICK_TLS_CA", str(paths.ca))
    monkeypatch.setenv("TELEPICK_TLS_CERT", str(paths.certificate))
    monkeypatch.setenv("TELEPICK_TLS_KEY", str(paths.private_key))
    assert cli.main(["-q", "replay", str(recording), "--connect", endpoint, "--rate", "10"]) == 0
    assert _until(lambda: robot.got(frames) == [b"recorded frame"])
    assert robot.got(keys.robot_stop(CELL)) == []
    assert robot.got(keys.robot_gripper(CELL)) == []
    assert ui.got(keys.robot_state(CELL)) == []


def test_health_command_reads_the_liveliness_token(
    clients: Callable[[str], Client], endpoint: str, certs: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    planner = clients("planner")
    token = planner.session.liveliness().declare_token(keys.health(CELL, "planner"))
    time.sleep(SETTLE_S)
    paths = cert_paths(certs, "detector")  # a health check runs with its container's certificate
    monkeypatch.setenv("TELEPICK_TLS_CA", str(paths.ca))
    monkeypatch.setenv("TELEPICK_TLS_CERT", str(paths.certificate))
    monkeypatch.setenv("TELEPICK_TLS_KEY", str(paths.private_key))
    assert cli.main(["-q", "health", "planner", "--connect", endpoint, "--timeout", "1"]) == 0
    assert cli.main(["-q", "health", "objectdb", "--connect", endpoint, "--timeout", "1"]) == 1
    token.undeclare()


def test_a_service_cannot_pose_as_another_on_health(clients: Callable[[str], Client]) -> None:
    capture, ui = clients("capture"), clients("ui")
    forged = capture.session.liveliness().declare_token(keys.health(CELL, "robot"))
    own = capture.session.liveliness().declare_token(keys.health(CELL, "capture"))
    time.sleep(SETTLE_S)
    alive = sorted(
        str(r.ok.key_expr) for r in ui.session.liveliness().get(keys.health(CELL, "*"), timeout=1.0) if r.ok
    )
    assert alive == [keys.health(CELL, "capture")]
    forged.undeclare()
    own.undeclare()


# -- the router container's configuration is the same ----------------------------------------------
def test_container_router_config_is_the_generated_one() -> None:
    path = DEPLOY / "zenoh" / "router.json5"
    assert path.read_text() == render_router_json5(), (
        "deploy/zenoh/router.json5 is stale: regenerate it (see its header)"
    )
    config = zenoh.Config.from_file(str(path))  # zenohd's own parser accepts it
    assert json.loads(config.get_json("access_control"))["default_permission"] == "deny"
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
