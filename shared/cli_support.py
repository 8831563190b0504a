"""Helpers every command-line module uses: bus flags and progress bars."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TypeVar

from .config import BusSettings, default_connect

__all__ = ["add_bus_arguments", "bus_settings_from_args", "progress"]

T = TypeVar("T")


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """``--connect``, ``--cell`` and ``--zenoh-config`` for a command that uses the bus."""
    group = parser.add_argument_group("bus")
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, repeatable (default: $TELEPICK_CONNECT or tcp/127.0.0.1:7447)",
    )
    group.add_argument("--cell", help="work cell key chunk (default: c1)")
    group.add_argument("--zenoh-config", type=Path, metavar="FILE", help="Zenoh JSON5 config file")


def bus_settings_from_args(args: argparse.Namespace) -> BusSettings:
    return BusSettings(
        connect=args.connect or default_connect(),
        cell=args.cell or "c1",
        zenoh_config=args.zenoh_config,
    )


def progress(iterable: Iterable[T], *, total: int | None = None, desc: str = "", unit: str = "it") -> Iterator[T]:
    """A tqdm bar on a terminal (stderr), nothing when output is piped."""
    from tqdm import tqdm

    yield from tqdm(iterable, total=total, desc=desc, unit=unit, disable=not sys.stderr.isatty(), leave=False)
