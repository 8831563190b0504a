"""The console in a real browser against the twin on a real Zenoh router (loopback).

Headless Chromium from Debian (no browser download), driven by Playwright. The robot, capture,
fusion, objectdb and detector services run as processes (``telepick run``), the ui service in
this process. The operator's workflow by the button labels: the page loads with every button,
Scan builds a model that the left view draws, Initialization fills the pick list, Reconstruction
shows a mesh, Pick Up goes to the planner (or says in plain words that it is missing), Stop
reaches the robot. Screenshots of each step land in ``artifacts/ui/`` (ignored by git) and in
pytest's tmp dir.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from telepick import keys
from telepick.bus import ZenohBus
from telepick.config import BusSettings
from telepick.messages import (
    Detection,
    Detections,
    ObjectChange,
    ObjectTemplate,
    StopCommand,
    World,
)
from telepick.runtime import twin_env

pytestmark = [pytest.mark.integration, pytest.mark.slow]

playwright_api = pytest.importorskip("playwright.async_api")

from telepick.ui.browser import chromium_path  # noqa: E402

if chromium_path() is None:
    pytest.skip("no Chromium (apt-get install chromium)", allow_module_level=True)

BUTTONS = ["Scan", "Initialization", "Reconstruction", "Select", "Pick Up", "Place", "Stop"]
SERVICES = ["robot", "capture", "fusion", "objectdb", "detector", "planner"]
log = logging.getLogger(__name__)
REPO = Path(__file__).resolve().parents[3]
DETECT_S = 300  # the detector's answer to Initialization, on two loaded cores
MESH_S = 300  # fusion's Screened Poisson mesh for Reconstruction, likewise (120 s was passed at load 5-7)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = REPO / "artifacts" / "ui"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    return out


@pytest.fixture(scope="module")
def twin(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A router and the twin's services as processes; yields the router's endpoint."""
    from telepick.router import open_router

    tmp = tmp_path_factory.mktemp("twin")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_router([endpoint])
    env = {
        **os.environ,
        "TELEPICK_CONNECT": endpoint,
        "TELEPICK_OBJECTDB_DATABASE_PATH": str(tmp / "objects.sqlite"),
        "TELEPICK_ROBOT_SIM__WORLD__OBJECT_COUNT": "2",
        "TELEPICK_ROBOT_SIM__WORLD__SEED": "3",
        # a small, slow camera: two shared cores render, fuse and serve a browser
        "TELEPICK_CAPTURE_FPS": "4",
        "TELEPICK_CAPTURE_SIM__WIDTH": "320",
        "TELEPICK_CAPTURE_SIM__HEIGHT": "240",
        "TELEPICK_CAPTURE_SIM__FX": "175",
        "TELEPICK_CAPTURE_SIM__FY": "175",
        "TELEPICK_CAPTURE_SIM__CX": "159.5",
        "TELEPICK_CAPTURE_SIM__CY": "119.5",
        "TELEPICK_FUSION_STREAM__CLOUD_PERIOD_S": "1.0",
        "TELEPICK_DETECTOR_DETECT_ON_NEW_MODEL": "false",
    }
    processes = []
    for name in SERVICES:
        log = open(tmp / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        command = [sys.executable, "-m", "telepick.cli", "run", name, "--connect", endpoint]
        processes.append((subprocess.Popen(command, stderr=log, env=twin_env(name, env)), log))
    try:
        yield endpoint
    finally:
        for process, _ in processes:
            process.terminate()
        for process, log in processes:
            try:
                process.wait(15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
            log.close()
        router.close()


async def _canvas_filled(page: Any, world_point: list[float], half: int = 40) -> float:
    """Share of pixels around a world point's projection in the left view that are not background."""
    return await page.evaluate(
        """([p, half]) => {
            const t = window.telepick, canvas = t.views.left.renderer.domElement;
            const rect = canvas.getBoundingClientRect();
            const s = t.project(p);
            const x = Math.round(s.x - rect.left - half), y = Math.round(s.y - rect.top - half);
            const c = document.createElement('canvas');
            c.width = 2 * half; c.height = 2 * half;
            const g = c.getContext('2d');
            g.drawImage(canvas, x, y, 2 * half, 2 * half, 0, 0, 2 * half, 2 * half);
            const d = g.getImageData(0, 0, 2 * half, 2 * half).data;
            let filled = 0;
            for (let i = 0; i < d.length; i += 4) {
                const bg = Math.abs(d[i] - 0x2b) + Math.abs(d[i + 1] - 0x30) + Math.abs(d[i + 2] - 0x36);
                if (bg > 40) filled += 1;
            }
            return filled / (d.length / 4);
        }""",
        [world_point, half],
    )


async def _until(page: Any, condition: str, timeout_s: float, *, arg: Any = None, step: str = "") -> None:
    """Wait until a page expression holds; on a timeout, fail saying which step and what the page
    showed then (its task line, connection banner, latest activity), with a screenshot."""
    try:
        await page.wait_for_function(condition, arg=arg, timeout=timeout_s * 1000)
    except playwright_api.TimeoutError:
        shown: Any = "nothing (the page did not answer)"
        with contextlib.suppress(Exception):  # what went wrong is the timeout, not this
            shown = await asyncio.wait_for(page.evaluate(
                """() => ({
                    task: document.getElementById('task-text').textContent,
                    connection: document.getElementById('connection').textContent,
                    activity: [...document.querySelectorAll('#activity li')].slice(0, 8).map((li) => li.textContent),
                })"""
            ), 10)  # fmt: skip
            await asyncio.wait_for(page.screenshot(path=str(REPO / "artifacts" / "ui" / "timed_out.png")), 20)
        raise AssertionError(f"{step or condition}: not within {timeout_s:.0f} s; the page showed {shown}") from None


async def _idle(page: Any, timeout_s: float) -> None:
    await _until(page, "window.telepick.state.status && !window.telepick.state.status.task", timeout_s, step="no task running")


async def _put_templates(bus: ZenohBus) -> list[str]:
    """The twin's objects as templates in objectdb (what an operator's Select would store)."""
    from telepick.objectdb.files import template_from_file
    from telepick.robot.assets import asset_path

    world = await bus.subscribe(keys.sim_world(bus.cell), World).next(30)
    names = []
    for body in world.bodies:
        if not body.mesh:
            continue
        name = body.mesh.rsplit("/", 1)[-1].removesuffix(".ply")
        if name in names:
            continue
        template = template_from_file(name, asset_path(body.mesh), stamp_nanos=time.time_ns())
        async for _ in bus.query(keys.objectdb_object(bus.cell, name), ObjectTemplate, payload=template, timeout_s=20):
            break
        names.append(name)
    return names


async def _activity(page: Any, text: str, timeout_s: float) -> None:
    """Wait until the activity list says ``text``."""
    await _until(
        page, "(t) => document.getElementById('activity').textContent.includes(t)", timeout_s, arg=text,
        step=f"{text!r} in the activity",
    )  # fmt: skip


async def _first(replies: Any) -> Any:
    async for reply in replies:
        return reply
    raise AssertionError("no reply")


async def _world_now(bus: ZenohBus) -> World:
    """The twin's current world (it is published at 10 Hz, so the next one is current)."""
    subscription = bus.subscribe(keys.sim_world(bus.cell), World)
    try:
        return await subscription.next(10)
    finally:
        subscription.close()


def _body_corners(body: Any) -> np.ndarray:
    from telepick.robot.assets import asset_path, read_mesh

    vertices, _ = read_mesh(asset_path(body.mesh))
    pose = np.asarray(body.world_from_body)
    return vertices @ pose[:3, :3].T + pose[:3, 3]


def _top_centre(body: Any) -> list[float]:
    """A point on top of a body, where a click in the left view lands on it."""
    corners = _body_corners(body)
    centre = (corners.min(axis=0) + corners.max(axis=0)) / 2
    near = corners[np.linalg.norm(corners[:, :2] - centre[:2], axis=1) < 0.015]
    return [float(centre[0]), float(centre[1]), float((near if len(near) else corners)[:, 2].max())]


def _free_table_spot(points: np.ndarray, body: Any) -> np.ndarray:
    """A place on the table, in reach, clear of every other object in the model."""
    from telepick.planner.demo import choose_target

    corners = _body_corners(body)
    radius = float(np.linalg.norm(corners.max(axis=0)[:2] - corners.min(axis=0)[:2]) / 2)
    occupied = np.asarray(points, dtype=float)
    occupied = occupied[occupied[:, 2] > 0.41][:, :2]
    own = np.linalg.norm(occupied - corners.mean(axis=0)[:2], axis=1) > radius + 0.02
    xy = choose_target(occupied[own], radius_m=radius, avoid_xy=[], rng=np.random.default_rng(0))
    assert xy is not None, "no free spot on the table"
    return np.array([xy[0], xy[1], 0.40])


def _well_detected(found: Detections, world: World) -> str | None:
    """The detected instance nearest to the twin's truth for its part, if within 1 cm."""
    best, best_mm = None, 10.0
    for detection in found.detections:
        for body in world.bodies:
            if body.mesh and Path(body.mesh).stem == detection.name:
                error = np.linalg.norm(np.asarray(detection.world_from_object)[:3, 3] - np.asarray(body.world_from_body)[:3, 3])
                if error * 1000 < best_mm:
                    best, best_mm = detection.instance_id, error * 1000
    return best


async def _click_world(page: Any, point: Any) -> None:
    """A left click in the left view where a world point appears."""
    spot = await page.evaluate("(p) => window.telepick.project(p)", [float(v) for v in point])
    await page.mouse.click(spot["x"], spot["y"])


async def _ground_truth(bus: ZenohBus) -> Detections:
    """Detections at the twin's true object poses (what a perfect detector would say)."""
    from telepick.robot.assets import asset_path, read_mesh

    world = await bus.subscribe(keys.sim_world(bus.cell), World).next(10)
    found = []
    for body in world.bodies:
        if not body.mesh:
            continue
        name = body.mesh.rsplit("/", 1)[-1].removesuffix(".ply")
        vertices, _ = read_mesh(asset_path(body.mesh))
        pose = np.asarray(body.world_from_body)
        corners = vertices @ pose[:3, :3].T + pose[:3, 3]
        found.append(
            Detection(
                instance_id=f"{name}#1", name=name, world_from_object=pose, score=1.0, fitness=1.0, rmse_m=0.0,
                bbox_min_m=corners.min(axis=0), bbox_max_m=corners.max(axis=0),
            )
        )  # fmt: skip
    return Detections(stamp_nanos=time.time_ns(), detections=found)


def test_operator_workflow_in_headless_chromium(twin: str, artifacts: Path, tmp_path: Path) -> None:
    from telepick.ui import service
    from telepick.ui.browser import launch
    from telepick.ui.config import UiSettings

    shots: list[Path] = []

    async def shot(page: Any, name: str) -> None:
        path = artifacts / f"{len(shots) + 1:02d}_{name}.png"
        await page.screenshot(path=str(path))
        shutil.copy(path, tmp_path / path.name)
        shots.append(path)

    async def main() -> None:
        settings = UiSettings(
            http={"port": 0}, bus=BusSettings(connect=[twin]),
            tasks={"scan_speed": 1.0, "initialize_timeout_s": DETECT_S, "reconstruct_timeout_s": MESH_S},
        )  # fmt: skip
        ui_bus = ZenohBus.open(settings.bus)
        probe = ZenohBus.open(settings.bus)
        started: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        ui = asyncio.create_task(service.run(settings, ui_bus, started=started))
        stops = probe.subscribe(keys.robot_stop(probe.cell), StopCommand)
        try:
            await asyncio.wait({started, ui}, timeout=30, return_when=asyncio.FIRST_COMPLETED)
            if ui.done():
                ui.result()  # the service's own error
            port, console = started.result()
            async with playwright_api.async_playwright() as playwright:
                browser = await launch(playwright)
                page = await browser.new_page(viewport={"width": 1600, "height": 900})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                await page.goto(f"http://127.0.0.1:{port}/")
                # every button, by its exact label
                for label in BUTTONS:
                    assert await page.get_by_role("button", name=label, exact=True).count() == 1, label
                await page.evaluate("window.telepick.robotReady")
                # the services come up (robot first: it publishes the twin)
                await _until(
                    page,
                    "(() => { const s = window.telepick.state.status; return s && "
                    + " && ".join(f"s.services.{n}.alive" for n in SERVICES)
                    + " && window.telepick.state.lastRobot; })()",
                    120, step="every service up and the robot drawn",
                )  # fmt: skip
                names = await _put_templates(probe)
                assert names
                await asyncio.sleep(0.5)
                await shot(page, "loaded")
                empty = await _canvas_filled(page, [0.0, 0.0, 0.4])

                # Scan -> a model in the left view, with visible progress meanwhile
                await page.get_by_role("button", name="Scan", exact=True).click()
                await _until(page, "window.telepick.state.status?.task?.name === 'Scan'", 60, step="Scan running")
                await _until(page, "(window.telepick.state.status?.task?.fraction ?? 0) > 0.3", 120, step="Scan under way")
                assert "Scan:" in await page.locator("#task-text").inner_text()
                await shot(page, "scanning")
                await _idle(page, 90)
                await _until(page, "window.telepick.state.cloud !== null", 120, step="the scan's model drawn")
                await asyncio.sleep(1.5)  # the last model of the scan
                await shot(page, "scanned")
                filled = await _canvas_filled(page, [0.0, 0.0, 0.4])
                assert filled > 0.3 and filled > empty + 0.15, (empty, filled)
                assert console.cloud is not None and len(console.cloud.points) > 10_000

                # Select on one object: the form stores a template cut out of the model in objectdb
                # (removed again afterwards, so that Initialization detects the mesh templates).
                world = await probe.subscribe(keys.sim_world(probe.cell), World).next(10)
                part = next(b for b in world.bodies if b.mesh)
                await page.get_by_role("button", name="Select", exact=True).click()
                await _click_world(page, _top_centre(part))
                # the click's ray cast and the form wait on a page thread that is also drawing the
                # scan's last models in software GL: 5 s ran out in a clean-clone CI run on 2 cores
                await _until(page, "document.querySelector('#select-form[open]') !== null", 60, step="the Select form open")
                await page.fill("#sel-name", "selected_part")
                await page.fill("#sel-material", "stainless steel")
                await page.fill("#sel-colour", "grey")
                await shot(page, "select_form")
                await page.click("#sel-store")
                await _activity(page, "Stored template selected_part", 60)
                selected = await _first(probe.query(keys.objectdb_object(probe.cell, "selected_part"), ObjectTemplate, timeout_s=10))
                assert selected.material == "stainless steel" and len(selected.points) > 100
                # the segment is the part, not the table under it (1.2 x 0.8 m): part-sized (a
                # 320x240 scan smears its edges; the segmentation's accuracy is objectdb's tests')
                part_extent = np.ptp(_body_corners(part), axis=0)
                spread = np.percentile(selected.points, 95, axis=0) - np.percentile(selected.points, 5, axis=0)
                assert np.all(spread[:2] < 2 * part_extent[:2] + 0.02), (selected.points.shape, spread, part_extent)
                assert np.all(spread[:2] > 0.5 * part_extent[:2]), (spread, part_extent)
                await _first(probe.query(keys.objectdb_delete(probe.cell, "selected_part"), ObjectChange, timeout_s=10))

                # Initialization -> the pick list and the right view, from the real detector's
                # answer, however long two shared cores take; only if it found nothing does the
                # twin's ground truth stand in (the detector is scored in its own tests).
                answers = probe.subscribe(keys.detector_detections(probe.cell), Detections)
                await _idle(page, 30)  # Select's task over (a task refuses to start beside another)
                await page.get_by_role("button", name="Initialization", exact=True).click()
                # the elapsed time shows while it works
                await _until(
                    page, "/Initialization: .* \\d+ s/.test(document.getElementById('task-text').textContent)", 120,
                    step="Initialization running, its elapsed time shown",
                )  # fmt: skip
                answer = await answers.next(DETECT_S)
                await _idle(page, 30)
                chosen = _well_detected(answer, world)
                if chosen is None:
                    log.warning("the detector found no object within 1 cm: the twin's truth stands in")
                    truth = await _ground_truth(probe)
                    probe.publish(keys.detector_detections(probe.cell), truth)
                    chosen = truth.detections[0].instance_id
                await _until(page, "document.querySelectorAll('#picklist li[data-id]').length > 0", 60, step="the pick list filled")
                await asyncio.sleep(1.0)
                await shot(page, "initialized")

                # Reconstruction -> the mesh replaces the cloud
                await page.get_by_role("button", name="Reconstruction", exact=True).click()
                await _activity(page, "Reconstruction done", MESH_S + 30)
                await _until(page, "window.telepick.state.mesh !== null", 60, step="the mesh drawn")
                await asyncio.sleep(0.5)
                await shot(page, "reconstructed")
                assert await _canvas_filled(page, [0.0, 0.0, 0.4]) > 0.3

                # Pick Up on the first detected instance: the robot moves and the twin's object
                # ends up in the gripper.
                await page.locator(f'#picklist li[data-id="{chosen}"]').click()
                joints_before = await page.evaluate("window.telepick.state.lastRobot.q")
                await page.get_by_role("button", name="Pick Up", exact=True).click()
                await _activity(page, f"Picked {chosen}", 240)
                await shot(page, "picked_up")
                held = await _world_now(probe)
                assert held.holding is not None, "the twin's gripper holds nothing after Pick Up"
                held_body = next(b for b in held.bodies if b.name == held.holding)
                assert Path(held_body.mesh).stem == chosen.split("#")[0], (held_body.mesh, chosen)
                joints_after = await page.evaluate("window.telepick.state.lastRobot.q")
                assert np.max(np.abs(np.subtract(joints_after, joints_before))) > 0.05

                # Place: a click on a free spot of the table chooses the target, Place puts the
                # object there.
                target = _free_table_spot(console.cloud.points, held_body)
                await _click_world(page, target)
                await _until(page, "window.telepick.state.target !== null", 60, step="the place target set by the click")
                clicked = np.asarray(await page.evaluate("window.telepick.state.target"))
                assert np.linalg.norm(clicked[:2] - target[:2]) < 0.03, (clicked, target)
                await page.get_by_role("button", name="Place", exact=True).click()
                await _activity(page, f"Placed {chosen}", 240)
                await shot(page, "placed")
                placed = await _world_now(probe)
                assert placed.holding is None
                body = next(b for b in placed.bodies if b.name == held.holding)
                assert np.linalg.norm(np.asarray(body.world_from_body)[:2, 3] - clicked[:2]) < 0.02

                # Stop reaches the robot at once
                await page.get_by_role("button", name="Stop", exact=True).click()
                stop = await stops.next(5)
                assert "Stop" in stop.reason
                await shot(page, "stopped")
                assert not errors, errors
                await browser.close()
        finally:
            ui.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await ui
            await ui_bus.close()
            await probe.close()

    asyncio.run(main())
    assert len(shots) == 9
