"""The unmodified ur-rtde client against the emulated controller: state, moveJ, servoJ, speedJ, stopJ."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")


def wait_until(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def dashboard(host: str, command: str) -> str:
    with socket.create_connection((host, 29999), timeout=5) as sock:
        sock.recv(1024)  # the welcome line
        sock.sendall(command.encode() + b"\n")
        return sock.recv(1024).decode().strip()


def test_receive_interface_reads_state_at_the_robot_rate(emulator) -> None:
    receive = rtde_receive.RTDEReceiveInterface(emulator.host)
    try:
        q = np.array(receive.getActualQ())
        assert np.allclose(q, emulator.status()["q"])
        assert receive.getRobotMode() == 7 and receive.getSafetyMode() == 1
        # The controller's own clock advances 2 ms per package (500 Hz, e-Series).
        stamps = set()
        start = time.monotonic()
        while time.monotonic() - start < 0.5:
            stamps.add(round(receive.getTimestamp(), 4))
            time.sleep(0.0005)
        cycles = np.array(sorted(stamps)) / 0.002
        assert len(stamps) > 5
        # Every package is stamped on the 2 ms grid of a 500 Hz controller (a loaded host may
        # make the Python reader skip packages, never change their clock).
        assert np.allclose(cycles, np.round(cycles), atol=1e-3)
        print(f"state rate seen through ur-rtde: {len(stamps) / 0.5:.0f} Hz")
    finally:
        receive.disconnect()


def test_movej_reaches_the_target_and_a_path_ends_at_its_last_waypoint(emulator) -> None:
    receive = rtde_receive.RTDEReceiveInterface(emulator.host)
    control = rtde_control.RTDEControlInterface(emulator.host)
    try:
        assert control.isProgramRunning()
        start = np.array(receive.getActualQ())
        goal = start + [0.3, -0.2, 0.1, 0.0, 0.2, -0.3]
        assert control.moveJ(goal.tolist(), 1.5, 4.0)
        # The receive interface's next package carries the final state.
        assert wait_until(lambda: np.abs(np.array(receive.getActualQ()) - goal).max() < 1e-9, 2.0)
        reached = np.array(receive.getActualQ())
        print(f"moveJ error: {np.abs(reached - goal).max():.2e} rad")
        assert np.abs(reached - goal).max() < 1e-9
        assert np.abs(receive.getActualQd()).max() == 0.0
        # A path with blends goes through the script text (6 significant digits).
        a, b = start + 0.1, start - 0.05
        path = [[*a, 1.0, 2.0, 0.0], [*b, 1.0, 2.0, 0.0]]
        assert control.moveJ(path)
        assert wait_until(lambda: np.abs(np.array(receive.getActualQ()) - b).max() < 1e-5, 2.0)
    finally:
        control.stopScript()
        control.disconnect()
        receive.disconnect()


def test_servoj_streams_and_stopj_halts_a_speedj(emulator) -> None:
    receive = rtde_receive.RTDEReceiveInterface(emulator.host)
    control = rtde_control.RTDEControlInterface(emulator.host)
    try:
        start = np.array(receive.getActualQ())
        target = start.copy()
        for i in range(1, 51):  # 0.4 s of setpoints at 125 Hz
            target = start + [0.002 * i, 0, 0, 0, 0, -0.001 * i]
            assert control.servoJ(target.tolist(), 0.0, 0.0, 0.008, 0.1, 300)
            time.sleep(0.008)
        assert wait_until(lambda: np.abs(np.array(receive.getActualQ()) - target).max() < 1e-6)
        control.servoStop()
        # speedJ, then stopJ: the joint decelerates to rest and stays there.
        assert control.speedJ([0.3, 0, 0, 0, 0, 0], 2.0, 0.008)
        assert wait_until(lambda: receive.getActualQd()[0] > 0.29)
        control.stopJ(4.0)
        assert wait_until(lambda: abs(receive.getActualQd()[0]) == 0.0)
        halted = np.array(receive.getActualQ())
        time.sleep(0.1)
        assert np.allclose(receive.getActualQ(), halted)
        assert halted[0] > target[0]
    finally:
        control.stopScript()
        control.disconnect()
        receive.disconnect()


def test_protective_stop_unlock_and_reupload(emulator) -> None:
    receive = rtde_receive.RTDEReceiveInterface(emulator.host)
    control = rtde_control.RTDEControlInterface(emulator.host)
    try:
        start = np.array(receive.getActualQ())
        assert control.moveJ((start + [0.8, 0, 0, 0, 0, 0]).tolist(), 0.5, 1.0, True)  # asynchronous
        time.sleep(0.2)
        assert emulator.control("protective_stop test") == "ok"
        assert wait_until(receive.isProtectiveStopped)
        assert not control.isProgramRunning()
        stopped_at = np.array(receive.getActualQ())
        assert 0 < stopped_at[0] - start[0] < 0.8
        assert "Cannot unlock" in dashboard(emulator.host, "unlock protective stop")  # the lockout
        time.sleep(0.35)
        assert dashboard(emulator.host, "unlock protective stop") == "Protective stop releasing"
        assert wait_until(lambda: not receive.isProtectiveStopped())
        assert control.reuploadScript()
        assert wait_until(control.isProgramRunning)
        assert control.moveJ(start.tolist(), 1.0, 2.0)
        assert wait_until(lambda: np.abs(np.array(receive.getActualQ()) - start).max() < 1e-9, 2.0)
    finally:
        control.stopScript()
        control.disconnect()
        receive.disconnect()
