"""The key grammar and the QoS of each stream."""

from __future__ import annotations

import pytest

from telepick import keys, qos


def test_keys_follow_the_grammar() -> None:
    assert keys.capture_rgbd("c1", "wrist") == "telepick/c1/capture/rgbd/wrist"
    assert keys.capture_rgbd("c1") == "telepick/c1/capture/rgbd/*"
    assert keys.robot_state("c1") == "telepick/c1/robot/state"
    assert keys.robot_execute("c2") == "telepick/c2/robot/execute"
    assert keys.health("c1", "fusion") == "telepick/c1/health/fusion"
    assert keys.objectdb_object("c1", "obj_04") == "telepick/c1/objectdb/objects/obj_04"
    assert keys.all_of_cell("c1") == "telepick/c1/**"


@pytest.mark.parametrize("bad", ["", "C1", "a/b", "has space", "-x", "a$"])
def test_bad_chunks_are_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        keys.key(bad, "robot", "state")


def test_qos_per_stream() -> None:
    assert qos.qos_for_key(keys.robot_stop("c1")) is qos.COMMAND
    assert qos.COMMAND.priority == "REAL_TIME" and qos.COMMAND.express
    assert qos.qos_for_key(keys.capture_rgbd("c1", "wrist")) is qos.SENSOR
    assert qos.SENSOR.block_when_congested  # large frames are never dropped on the wire
    assert qos.qos_for_key(keys.robot_state("c1")) is qos.STATE
    assert qos.qos_for_key(keys.log("c1", "fusion")) is qos.EVENT
    assert qos.qos_for_key("some/other/key") is qos.EVENT
    assert qos.qos_for_key(keys.fusion_cloud("c1")) is qos.BULK
