"""Service settings: defaults < file < environment < flags; bad files are refused clearly."""

from __future__ import annotations

import json
from pathlib import Path
from typing import ClassVar

import pytest
from pydantic import BaseModel

from telepick.config import BusSettings, ServiceSettings, load_settings, zenoh_config
from telepick.errors import ConfigError


class Rates(BaseModel):
    state_hz: float = 125.0
    burst: int = 3


class DemoSettings(ServiceSettings):
    service_name: ClassVar[str] = "demo"
    speed_scale: float = 0.5
    rates: Rates = Rates()


def test_defaults_file_environment_and_overrides(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert load_settings(DemoSettings).speed_scale == 0.5
    path = tmp_path / "demo.yaml"
    path.write_text("speed_scale: 0.25\nrates:\n  burst: 7\nbus:\n  cell: c9\n")
    from_file = load_settings(DemoSettings, path)
    assert (from_file.speed_scale, from_file.rates.burst, from_file.rates.state_hz, from_file.bus.cell) == (0.25, 7, 125.0, "c9")
    monkeypatch.setenv("TELEPICK_DEMO_SPEED_SCALE", "0.75")
    monkeypatch.setenv("TELEPICK_DEMO_BUS__CONNECT", '["tcp/127.0.0.1:9999"]')
    from_env = load_settings(DemoSettings, path)
    assert from_env.speed_scale == 0.75
    assert from_env.bus.connect == ["tcp/127.0.0.1:9999"]
    assert load_settings(DemoSettings, path, speed_scale=0.1).speed_scale == 0.1


def test_telepick_connect_is_the_default_endpoint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TELEPICK_CONNECT", "tcp/127.0.0.1:1111, tcp/127.0.0.1:2222")
    assert BusSettings().connect == ["tcp/127.0.0.1:1111", "tcp/127.0.0.1:2222"]
    monkeypatch.delenv("TELEPICK_CONNECT")
    assert BusSettings().connect == ["tcp/127.0.0.1:7447"]


@pytest.mark.parametrize(
    ("text", "message"),
    [("speed_scale: [1, 2", "not valid"), ("- a\n- b\n", "mapping"), ("speed_scale: fast\n", "speed_scale"), ("nope: 1\n", "nope")],
)
def test_bad_files_are_refused(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_settings(DemoSettings, path)


def test_missing_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_settings(DemoSettings, tmp_path / "missing.yaml")


def test_zenoh_config_turns_scouting_off_and_sets_endpoints(tmp_path: Path) -> None:
    config = zenoh_config(BusSettings(connect=["tcp/127.0.0.1:7000"], listen=["tcp/127.0.0.1:7001"]))
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    bad = tmp_path / "z.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ConfigError):
        zenoh_config(BusSettings(zenoh_config=bad))
