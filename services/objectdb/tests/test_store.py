"""The SQLite store: versions, refusals, persistence, concurrent writers, a killed writer."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from telepick.errors import InputError
from telepick.messages import ObjectTemplate, TemplateGrasps
from telepick.objectdb.store import DuplicateNameError, ObjectNotFoundError, ObjectStore


def template(name: str, n: int = 50, seed: int = 0, **extra: object) -> ObjectTemplate:
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3)).astype(np.float32)
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    colours = rng.integers(0, 255, size=(n, 3), dtype=np.uint8)
    return ObjectTemplate(stamp_nanos=1, name=name, points=points, normals=normals, colours=colours, **extra)


def test_put_get_roundtrip_keeps_arrays_and_properties(tmp_path: Path) -> None:
    store = ObjectStore(tmp_path / "lib.sqlite")
    original = template("plug", material="steel", colour="grey", notes="two pins")
    stored = store.put(original)
    assert stored.version == 1 and stored.created_nanos == stored.updated_nanos > 0
    got = store.get("plug")
    assert np.array_equal(got.points, original.points)
    assert np.array_equal(got.colours, original.colours)
    assert (got.material, got.colour, got.notes) == ("steel", "grey", "two pins")


def test_duplicates_are_refused_and_replacing_adds_a_version(tmp_path: Path) -> None:
    store = ObjectStore(tmp_path / "lib.sqlite")
    first = store.put(template("plug"))
    with pytest.raises(DuplicateNameError, match="already exists"):
        store.put(template("plug", seed=1))
    second = store.put(template("plug", seed=1), replace=True)
    assert second.version == 2 and second.created_nanos == first.created_nanos
    assert store.versions("plug") == [1, 2]
    assert not np.array_equal(store.get("plug").points, store.get("plug", 1).points)
    [info] = store.list()
    assert info.version == 2 and info.point_count == 50


def test_missing_names_are_reported(tmp_path: Path) -> None:
    store = ObjectStore(tmp_path / "lib.sqlite")
    with pytest.raises(ObjectNotFoundError, match="no object named 'nope'"):
        store.get("nope")
    with pytest.raises(ObjectNotFoundError):
        store.delete("nope")


def test_persistence_across_restarts(tmp_path: Path) -> None:
    path = tmp_path / "lib.sqlite"
    store = ObjectStore(path)
    store.put(template("a"))
    store.put(template("b"))
    store.delete("a")
    store.close()
    reopened = ObjectStore(path)
    assert reopened.names() == ["b"]
    assert np.array_equal(reopened.get("b").points, template("b").points)
    assert reopened.check() == "ok"


def test_concurrent_puts_from_threads_all_land(tmp_path: Path) -> None:
    store = ObjectStore(tmp_path / "lib.sqlite")
    errors: list[BaseException] = []

    def writer(worker: int) -> None:
        try:
            for i in range(10):
                store.put(template(f"w{worker}_{i}", seed=i))
                store.put(template("shared", seed=worker * 100 + i), replace=True)
        except BaseException as error:  # pragma: no cover - reported below
            errors.append(error)

    threads = [threading.Thread(target=writer, args=(w,)) for w in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(store.names()) == 41
    assert store.versions("shared") == list(range(1, 41))  # no version lost or repeated


_WRITER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from telepick.messages import ObjectTemplate
    from telepick.objectdb.store import ObjectStore

    store = ObjectStore(sys.argv[1])
    points = np.random.default_rng(0).normal(size=(20000, 3)).astype(np.float32)
    i = 0
    while True:
        store.put(ObjectTemplate(stamp_nanos=1, name=f"{sys.argv[2]}{i}", points=points))
        print(i, flush=True)
        i += 1
    """
)


def test_concurrent_puts_from_processes_and_a_killed_writer_lose_nothing_committed(tmp_path: Path) -> None:
    path = tmp_path / "lib.sqlite"
    ObjectStore(path)
    procs = [
        subprocess.Popen([sys.executable, "-c", _WRITER, str(path), prefix], stdout=subprocess.PIPE, text=True)
        for prefix in ("p", "q")
    ]
    committed: dict[str, list[int]] = {"p": [], "q": []}
    deadline = time.monotonic() + 60
    # Read until both have committed a few, then kill them mid-stream (SIGKILL: no cleanup).
    for prefix, proc in zip(("p", "q"), procs, strict=True):
        assert proc.stdout is not None
        while len(committed[prefix]) < 5 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line:
                committed[prefix].append(int(line))
    for proc in procs:
        os.kill(proc.pid, signal.SIGKILL)
    for prefix, proc in zip(("p", "q"), procs, strict=True):
        rest, _ = proc.communicate()
        committed[prefix].extend(int(x) for x in rest.split())
    store = ObjectStore(path)
    assert store.check() == "ok"
    names = set(store.names())
    for prefix, done in committed.items():
        assert len(done) >= 5
        assert {f"{prefix}{i}" for i in done} <= names  # every acknowledged put survived
        for name in (f"{prefix}{i}" for i in done[-2:]):
            assert len(store.get(name).points) == 20000


def test_grasps_are_kept_with_their_version_and_dropped_by_a_new_one(tmp_path: Path) -> None:
    store = ObjectStore(tmp_path / "lib.sqlite")
    store.put(template("plug"))
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[:, 2, 3] = [0.01, 0.02, 0.03]
    grasps = TemplateGrasps(object_from_tcp=poses, width_m=np.array([0.02, 0.03, 0.04]), quality=np.array([0.9, 0.5, 0.1]))
    with_grasps = store.attach_grasps("plug", 1, grasps)
    assert with_grasps.version == 1
    reopened = ObjectStore(tmp_path / "lib.sqlite").get("plug")
    assert reopened.version == 1 and np.array_equal(reopened.grasps.object_from_tcp, poses)
    assert np.array_equal(reopened.grasps.quality, [0.9, 0.5, 0.1]) and store.list()[0].version == 1
    with pytest.raises(ObjectNotFoundError):
        store.attach_grasps("socket", 1, grasps)
    # a new version's geometry needs its own grasps: the old ones are not carried over ...
    assert store.put(reopened, replace=True).grasps is None and store.get("plug").grasps is None
    assert store.get("plug", version=1).grasps is not None
    # ... and grasps computed for the old version are refused
    with pytest.raises(InputError, match="version 2 now"):
        store.attach_grasps("plug", 1, grasps)


def test_grasps_must_have_one_row_each() -> None:
    with pytest.raises(ValueError, match="one row per grasp"):
        TemplateGrasps(object_from_tcp=np.zeros((2, 4, 4)), width_m=np.zeros(3), quality=np.zeros(2))
