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
import sys
from pathlib import Path

from .cli_support import add_bus_arguments, bus_settings_from_args
from .errors import TelepickError
from .runtime import SERVICES

__all__ = ["build_parser", "main"]

log = logging.getLogger("telepick.cli")


# -- bus commands --------------------------------------------------------------------------------
def _cmd_router(args: argparse.Namespace) -> int:
    from .router import run_router

    run_router(args.listen, connect=args.connect or [])
    return 0


def _cmd_up(args: argparse.Namespace) -> int:
    from .up import run_up

    return run_up(listen=args.listen, services=args.services, restart=not args.no_restart)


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
        bus.session.close()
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

    return run_bench(as_json=args.json, count_large=args.frames, count_small=args.small)


# -- parser -------------------------------------------------------------------------------------
def _service_cli(name: str) -> object | None:
    try:
        return importlib.import_module(f"telepick.{name}.cli")
    except ModuleNotFoundError as error:
        if error.name == f"telepick.{name}.cli":
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="telepick", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("router", help="run a Zenoh router (zenoh-python, router mode)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="default tcp/127.0.0.1:7447; repeatable")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="another router to connect to")
    p.set_defaults(func=_cmd_router)

    p = sub.add_parser("up", help="the embedded default: a router and every service, each in its own process")
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT", help="the router's endpoint")
    p.add_argument("--services", nargs="+", choices=SERVICES, help="only these services (default: all built)")
    p.add_argument("--no-restart", action="store_true", help="do not restart a service that dies")
    p.set_defaults(func=_cmd_up)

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
    q.add_argument("--frames", type=int, default=200, help="1.5 MB frames per run (default 200)")
    q.add_argument("--small", type=int, default=5000, help="64 B messages per run (default 5000)")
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
