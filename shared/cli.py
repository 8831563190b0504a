"""The ``telepick`` command line.

Bus-level commands live here; each service package adds its own commands (and benchmarks) through
``telepick.<service>.cli.add_commands`` / ``add_benchmarks``, imported lazily so that ``telepick
--help`` stays fast and a service's heavy dependencies load only when its command runs.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from pathlib import Path

from .cli_support import add_bus_arguments, bus_settings_from_args
from .errors import ConfigError, TelepickError
from .runtime import SERVICES

__all__ = ["build_parser", "main"]

log = logging.getLogger("telepick.cli")


# -- bus commands --------------------------------------------------------------------------------
def _certs_dir(args: argparse.Namespace) -> Path | None:
    """``--certs`` (or the default directory) when ``--secure``; None for the open bus."""
    if not args.secure:
        if args.certs is not None:
            raise ConfigError("--certs needs --secure")
        return None
    from .certs import default_certs_dir

    return args.certs or default_certs_dir()


def _cmd_router(args: argparse.Namespace) -> int:
    from .router import run_router

    run_router(args.listen, connect=args.connect or [], certs=_certs_dir(args))
    return 0


def _cmd_up(args: argparse.Namespace) -> int:
    from .up import run_up

    certs = _certs_dir(args)
    if certs is not None:
        from .certs import ensure_dev_certs

        if ensure_dev_certs(certs):
            log.warning("made development certificates in %s (not for the real cell)", certs)
    return run_up(listen=args.listen, services=args.services, restart=not args.no_restart, certs=certs)


def _cmd_certs(args: argparse.Namespace) -> int:
    from .certs import write_certs

    written = write_certs(
        args.dir, router_hosts=args.host or [], overwrite=args.force, group_readable=args.group_readable
    )
    for path in written:
        print(path)
    log.info("development CA and certificates in %s: keep ca.key off the cell's machines", args.dir)
    return 0


def _cmd_health(args: argparse.Namespace) -> int:
    import asyncio

    from . import keys
    from .bus import ZenohBus

    name = args.service or os.environ.get("TELEPICK_SERVICE", "").strip()
    if not name:
        raise ConfigError("which service? give SERVICE or set TELEPICK_SERVICE")
    settings = bus_settings_from_args(args)
    if not args.cell:  # the cell the service itself runs on, from its own settings' variable
        cell = os.environ.get(f"TELEPICK_{name.upper()}_BUS__CELL", "").strip()
        settings = settings.model_copy(update={"cell": cell or settings.cell})
    bus = ZenohBus.open(settings)
    try:
        alive = asyncio.run(bus.alive(keys.health(settings.cell, name), timeout_s=args.timeout))
    finally:
        bus.close_now()
    if not alive:
        print(f"{name}: no liveliness token on {keys.health(settings.cell, name)}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"{name}: alive ({', '.join(alive)})")
    return 0


def _cmd_deploy(args: argparse.Namespace) -> int:
    from .deploy_docker import run_deploy

    return run_deploy(args)


def _cmd_run(args: argparse.Namespace) -> int:
    from .runtime import run_service

    bus: dict[str, object] = {}
    if args.connect:
        bus["connect"] = args.connect
    if args.cell:
        bus["cell"] = args.cell
    if args.zenoh_config:
        bus["zenoh_config"] = args.zenoh_config
    return run_service(args.service, args.config, bus_overrides=bus)


def _cmd_config(args: argparse.Namespace) -> int:
    import yaml

    from .config import load_settings
    from .runtime import load_service

    settings = load_settings(load_service(args.service).Settings, args.config)
    print(yaml.safe_dump(settings.model_dump(mode="json"), sort_keys=False), end="")
    return 0


def _cmd_record(args: argparse.Namespace) -> int:
    from .record import record

    bar = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(desc=f"recording {args.out}", unit=" msg")

    def on_progress(messages: int, size: int) -> None:
        if bar is not None:
            bar.n = messages
            bar.set_postfix_str(f"{size / 1e6:.1f} MB")
            bar.refresh()

    recorder = record(args.out, args.keys or ["telepick/**"], bus_settings_from_args(args), duration_s=args.duration, on_progress=on_progress)
    if bar is not None:
        bar.close()
    print(f"{recorder.writer.messages} messages, {recorder.writer.bytes} bytes -> {args.out}", file=sys.stderr)
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    import signal
    import threading

    from .bus import ZenohBus
    from .replay import replay, select_messages

    messages = select_messages(args.input, key_exprs=args.keys or (), start_s=args.start, end_s=args.end)
    if not messages:
        log.warning("nothing to replay in %s with these filters", args.input)
        return 0
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bus = ZenohBus.open(bus_settings_from_args(args))
    from tqdm import tqdm

    bar = tqdm(total=None if args.loop else len(messages), desc="replay", unit=" msg", disable=not sys.stderr.isatty())
    try:
        stats = replay(bus, messages, rate=args.rate, loop=args.loop, should_stop=stop.is_set, on_message=lambda _: bar.update())
    finally:
        bar.close()
        bus.close_now()
    log.info("published %d messages (latest %.1f ms behind schedule)", stats.published, stats.late_max_ms)
    return 0


def _cmd_mcap_info(args: argparse.Namespace) -> int:
    from .mcapfile import read_info

    info = read_info(args.input)
    if args.json:
        print(json.dumps(info.as_dict(), indent=1))
        return 0
    print(f"file:      {info.path}{'' if info.complete else '  (ends early: recorder was killed)'}")
    print(f"messages:  {info.messages}")
    print(f"duration:  {info.duration_s:.3f} s")
    print(f"schemas:   {', '.join(info.schemas) or '-'}")
    print("channels:")
    for c in info.channels:
        print(f"  {c.id:>3}  {c.key}  [{c.message_encoding}{'; ' + c.schema if c.schema else ''}]  {c.messages} msg")
    return 0


def _cmd_bench_bus(args: argparse.Namespace) -> int:
    from .bench_bus import run_bench

    return run_bench(as_json=args.json, count_large=args.frames, count_small=args.small, rounds=args.rounds)


# -- parser -------------------------------------------------------------------------------------
def _service_cli(name: str) -> object | None:
    try:
        return importlib.import_module(f"telepick.{name}.cli")
    except ModuleNotFoundError as error:
        if error.name == f"telepick.{name}.cli":
            return None
        raise


def _add_secure_arguments(parser: argparse.ArgumentParser, *, make: bool = False) -> None:
    group = parser.add_argument_group("closed bus")
    group.add_argument(
        "--secure", action="store_true",
        help="TLS only, client certificates required, access control by certificate name",
    )
    group.add_argument(
        "--certs", type=Path, metavar="DIR",
        help="from telepick certs (default: $TELEPICK_CERTS or ~/.local/share/telepick/certs"
        + (", made if missing)" if make else ")"),
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="telepick",
        description="3D modelling, texture-less object detection and click-to-pick teleoperation for remote robot cells.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("router", help="run a Zenoh router (zenoh-python, router mode)")
    p.add_argument(
        "--listen", action="append", metavar="ENDPOINT",
        help="default tcp/127.0.0.1:7447 (tls/127.0.0.1:7447 with --secure); repeatable",
    )
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="another router to connect to")
    _add_secure_arguments(p)
    p.set_defaults(func=_cmd_router)

    p = sub.add_parser("up", help="the embedded default: a router and every service, each in its own process")
    p.add_argument(
        "--listen", metavar="ENDPOINT",
        help="the router's endpoint (default tcp/127.0.0.1:7447, tls/127.0.0.1:7447 with --secure)",
    )
    p.add_argument("--services", nargs="+", choices=SERVICES, help="only these services (default: all built)")
    p.add_argument("--no-restart", action="store_true", help="do not restart a service that dies")
    _add_secure_arguments(p, make=True)
    p.set_defaults(func=_cmd_up)

    p = sub.add_parser("certs", help="make a development CA and a certificate per service (closed bus)")
    p.add_argument("dir", type=Path, metavar="DIR", help="where ca.pem, <name>.pem and <name>.key go")
    p.add_argument(
        "--host", action="append", metavar="NAME",
        help="another host name or address the router is reached by (two hosts); repeatable",
    )
    p.add_argument("--force", action="store_true", help="replace an existing CA")
    p.add_argument(
        "--group-readable", action="store_true",
        help="keys 0640 instead of 0600, for containers that read them through their group (ca.key stays 0600)",
    )
    p.set_defaults(func=_cmd_certs)

    p = sub.add_parser("health", help="exit 0 when a service's liveliness token is on the bus (health checks)")
    p.add_argument("service", nargs="?", help="default: $TELEPICK_SERVICE")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="how long to wait for the answer")
    add_bus_arguments(p)
    p.set_defaults(func=_cmd_health)

    p = sub.add_parser("deploy", help="run the containers of deploy/compose.yml through the Docker engine")
    deploy_sub = p.add_subparsers(dest="deploy_command", required=True, metavar="COMMAND")
    for name, text in (
        ("up", "build or pull the images, start the router and the services, wait for health"),
        ("down", "stop and remove the containers (volumes stay unless --volumes)"),
        ("status", "the containers and their health"),
    ):
        q = deploy_sub.add_parser(name, help=text)
        q.add_argument("--profile", default=None, metavar="P", help="sim (default), ursim or real")
        q.add_argument("--file", type=Path, metavar="COMPOSE.yml", help="default: deploy/compose.yml")
        q.add_argument("--project", default="telepick", help="the compose project name (default telepick)")
        if name == "up":
            q.add_argument("--certs", type=Path, metavar="DIR", help="certificates (default: $TELEPICK_CERTS or the user's)")
            q.add_argument("--no-build", action="store_true", help="use the images as they are")
            q.add_argument("--timeout", type=float, default=300.0, metavar="S", help="how long to wait for health")
        if name == "down":
            q.add_argument("--volumes", action="store_true", help="also remove the named volumes")
        q.set_defaults(func=_cmd_deploy)

    p = sub.add_parser("run", help="run one service")
    p.add_argument("service", choices=SERVICES)
    p.add_argument("--config", type=Path, metavar="FILE", help="YAML or JSON settings (only the keys it has)")
    add_bus_arguments(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("config", help="print a service's settings (defaults < file < environment)")
    p.add_argument("service", choices=SERVICES)
    p.add_argument("--config", type=Path, metavar="FILE")
    p.set_defaults(func=_cmd_config)

    p = sub.add_parser("record", help="record samples of key expressions to an MCAP file")
    p.add_argument("out", type=Path, metavar="OUT.mcap")
    p.add_argument("--keys", action="append", metavar="KEYEXPR", help="repeatable (default: telepick/**)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    add_bus_arguments(p)
    p.set_defaults(func=_cmd_record)

    p = sub.add_parser("replay", help="publish an MCAP recording again with its original timing")
    p.add_argument("input", type=Path, metavar="IN.mcap")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.add_argument("--keys", action="append", metavar="KEYEXPR", help="only keys matching these; repeatable")
    p.add_argument("--start", type=float, metavar="S", help="skip the first S seconds")
    p.add_argument("--end", type=float, metavar="S", help="stop at S seconds from the start")
    add_bus_arguments(p)
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser("mcap", help="inspect MCAP recordings")
    mcap_sub = p.add_subparsers(dest="mcap_command", required=True, metavar="COMMAND")
    q = mcap_sub.add_parser("info", help="channels, schemas, message counts, duration")
    q.add_argument("input", type=Path, metavar="IN.mcap")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=_cmd_mcap_info)

    bench = sub.add_parser("bench", help="benchmarks: ours side by side with the reference, ratios printed")
    bench_sub = bench.add_subparsers(dest="bench", required=True, metavar="BENCHMARK")
    q = bench_sub.add_parser("bus", help="typed bus vs raw zenoh-python through a router")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.add_argument("--frames", type=int, default=200, help="1.5 MB frames per burst (default 200)")
    q.add_argument("--small", type=int, default=5000, help="64 B messages per burst (default 5000)")
    q.add_argument("--rounds", type=int, default=5, help="alternating typed/raw rounds per case (default 5)")
    q.set_defaults(func=_cmd_bench_bus)

    for name in SERVICES:
        module = _service_cli(name)
        if module is None:
            continue
        if hasattr(module, "add_commands"):
            module.add_commands(sub)
        if hasattr(module, "add_benchmarks"):
            module.add_benchmarks(bench_sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return int(args.func(args) or 0)
    except TelepickError as error:
        log.error("%s", error)
        print(f"telepick: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
