"""The `drivesim` command.

    drivesim up [--profile NAME]          start the router and every service of a profile
    drivesim run SERVICE [--connect EP]    run one service (e.g. on the platform's box)
    drivesim status                        list live services and their status
    drivesim params get|set SERVICE ...    read or change a service's parameters
    drivesim config show                   print the effective rig configuration
    drivesim schemas                       print the message JSON Schemas
    drivesim docs                          regenerate the generated parts of docs/
    drivesim router                        run the rig's Zenoh router alone

Every command that talks to the rig takes --config FILE (or $DRIVESIM_CONFIG), --rig NAME and
--router ENDPOINT; with none of them you get the embedded single-machine defaults.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drivesim.common.config import ConfigError, RigConfig, load_rig
from drivesim.common.logs import setup_logging
from drivesim.common.version import VERSION

# Modules that add their own commands: each has register(subparsers, rig_options) and sets
# `func` on its parsers with set_defaults(func=handler); handler(args) returns an exit code.
EXTENSIONS: list[str] = [
    "drivesim.services.input.calibrate",
    "drivesim.services.recorder.cli",
    "drivesim.services.experiment.console",
    "drivesim.services.experiment.simulate",  # adds 'experiment simulate' to console's 'experiment'
    "drivesim.services.platform.cli",
    "drivesim.services.cueing.analyze_cli",
    "drivesim.services.demo",
    "drivesim.services.certs",
    "drivesim.services.viewer.cli",
]


def rig_options(p: argparse.ArgumentParser) -> None:
    """Add --config, --rig and --router to a command that talks to the rig."""
    g = p.add_argument_group("rig")
    g.add_argument("--config", metavar="FILE", help="rig file (TOML); default $DRIVESIM_CONFIG or built-in")
    g.add_argument("--rig", metavar="NAME", help="rig name: the key prefix is drivesim/NAME/ (default: 'default')")
    g.add_argument(
        "--router", "--connect", dest="router", metavar="ENDPOINT",
        help="the rig's router endpoint, e.g. tcp/192.168.1.10:7447 (default tcp/127.0.0.1:7447)",
    )  # fmt: skip


def load_config(args: argparse.Namespace) -> RigConfig:
    """The rig config for a command with rig_options."""
    return load_rig(args.config).with_overrides(rig=args.rig, router=args.router)


def parse_value(text: str) -> Any:
    """A command-line value as TOML would read it: 90, 0.5, true, "lab", [1, 2]."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word is a string


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drivesim",
        description="Research driving simulator: services over Zenoh (input, physics, cueing, platform, "
        "experiment, recorder).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run 'drivesim COMMAND --help' for a command's options.",
    )
    parser.add_argument("--version", action="version", version=f"drivesim {VERSION}")
    parser.add_argument(
        "--log", metavar="LEVEL", help="log level (DEBUG, INFO, WARNING); default $DRIVESIM_LOG or INFO"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("up", help="start the router and every service of a profile (Ctrl-C stops all)")
    p.add_argument(
        "--profile", help="profile name in deploy/profiles or a profile file (default: the rig's, 'embedded')"
    )
    p.add_argument("--host", default="local", help="start only this host's part of the profile (default: local)")
    rig_options(p)

    p = sub.add_parser("run", help="run one service in this process")
    p.add_argument("service", help="service name (see 'drivesim run --list') or module:Class")
    p.add_argument("--instance", default="main", help="instance name (default: main)")
    p.add_argument(
        "--mode", choices=["peer", "client"],
        help="how to join: peer (same host as the router) or client (another machine); default from the rig file",
    )  # fmt: skip
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a parameter")
    p.add_argument(
        "--ready-file", metavar="FILE",
        help="create FILE once the service is on the bus and running (for launchers that start others after it)",
    )  # fmt: skip
    p.add_argument(
        "--no-realtime", action="store_true",
        help="run a frame-path service (physics, cueing, platform) at normal priority instead of SCHED_FIFO",
    )  # fmt: skip
    rig_options(p)

    p = sub.add_parser("router", help="run the rig's Zenoh router alone")
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="listen here instead of the rig's router endpoint",
    )
    rig_options(p)

    p = sub.add_parser("status", help="list live services (from liveliness) with their status")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for answers (default 2)")
    rig_options(p)

    p = sub.add_parser("params", help="read or change a running service's parameters")
    p.add_argument("action", choices=["get", "set"])
    p.add_argument("target", help="SERVICE or SERVICE/INSTANCE")
    p.add_argument("values", nargs="*", metavar="KEY=VALUE", help="for set: the parameters to change")
    rig_options(p)

    p = sub.add_parser("config", help="show the effective configuration")
    p.add_argument("action", choices=["show"])
    p.add_argument("--json", action="store_true", help="print JSON")
    rig_options(p)

    p = sub.add_parser("schemas", help="print the JSON Schema of every message type")

    p = sub.add_parser("docs", help="regenerate the key/message table and schemas in docs/ from the registry")
    p.add_argument("--write", metavar="DOCS_DIR", default="docs", help="the docs folder (default: ./docs)")

    for module_name in EXTENSIONS:
        importlib.import_module(module_name).register(sub, rig_options)
    return parser


def main(argv: Sequence[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    setup_logging(f"drivesim-{args.command}", args.log)
    try:
        handler = getattr(args, "func", None) or COMMANDS[args.command]
        code = handler(args)
    except ConfigError as exc:
        print(f"drivesim: {exc}", file=sys.stderr)
        code = 2
    except LookupError as exc:
        print(f"drivesim: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        code = 2
    sys.exit(code)


# ---------------------------------------------------------------- commands


def cmd_up(args: argparse.Namespace) -> int:
    from drivesim.services.launcher import Launcher, load_profile

    cfg = load_config(args)
    profile = load_profile(args.profile or cfg.profile)
    return Launcher(profile, cfg, args.config, host=args.host).run()


def cmd_run(args: argparse.Namespace) -> int:
    from drivesim.common.bus import Bus
    from drivesim.common.clock import SystemClock, tighten_timer_slack
    from drivesim.common.runtime import build_core, run_core
    from drivesim.services.registry import load_core_class

    tighten_timer_slack()  # before any thread starts, so all of them inherit it
    cfg = load_config(args)
    core_cls = load_core_class(args.service)
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set needs KEY=VALUE, got {item!r}")
        overrides[key.strip()] = parse_value(value.strip())
    core = build_core(core_cls, cfg, args.instance, overrides)
    setup_logging(f"{core.service}/{core.instance}", args.log)
    role = args.mode or cfg.zenoh.mode
    # On a secured rig the session presents the service's own certificate (CN = service name).
    try:
        bus = Bus.open(cfg, role, identity=core.service)
    except ConfigError:
        raise
    except Exception as exc:  # zenoh raises its own error type for an unreachable router
        raise ConfigError(unreachable(cfg, exc, core.service)) from None
    ready = (lambda: Path(args.ready_file).touch()) if args.ready_file else None
    with bus:
        return run_core(core, bus, SystemClock(), ready=ready, realtime=not args.no_realtime)


def cmd_router(args: argparse.Namespace) -> int:
    from drivesim.services.router import run_router

    setup_logging("router", args.log)
    return run_router(load_config(args), args.listen)


def unreachable(cfg: RigConfig, exc: Exception, identity: str) -> str:
    """Why a session could not open, and what to run to find out on a secured rig."""
    text = f"cannot reach the rig's router at {cfg.zenoh.router}: {str(exc).split(' at /')[0].rstrip('.! ')}"
    if not cfg.zenoh.secure:
        return text + " (is the router up? drivesim up starts it)"
    config = f" --config {cfg.source}" if cfg.text else ""
    try:
        from drivesim.services.launcher import load_profile

        router_host = load_profile(cfg.profile).router_host
    except ConfigError:
        router_host = "HOST"
    return (
        f"{text}. Is the router's host up (drivesim up --host {router_host})? To tell a stopped router, a "
        f"blocked port and certificates of another CA apart, run: drivesim certs check {cfg.zenoh.certs}{config} "
        f"--identity {identity} --online"
    )


def tool_bus(args: argparse.Namespace) -> Any:
    """A client session to the rig for a command-line tool, with a clear error if unreachable."""
    from drivesim.common.bus import Bus

    cfg = load_config(args)
    try:
        return Bus.open(cfg, "client")
    except Exception as exc:  # zenoh raises its own error type for an unreachable router
        raise ConfigError(unreachable(cfg, exc, "operator")) from None


def cmd_status(args: argparse.Namespace) -> int:
    with tool_bus(args) as bus:
        alive = bus.alive(timeout_s=args.timeout)
        statuses = {}
        for _key, st in bus.query("status", timeout_s=args.timeout).replies:
            statuses[(st.service, st.instance)] = st
    rows = []
    for service, instance in alive:
        st = statuses.get((service, instance))
        rows.append(
            {
                "service": service,
                "instance": instance,
                "state": st.lifecycle.value if st else "?",
                "host": st.host if st else "?",
                "pid": st.pid if st else None,
                "uptime_s": round(st.uptime_s, 1) if st else None,
                "version": st.version if st else "?",
                "last_error": st.last_error if st else "no status answer",
                "rates_hz": {k: round(v, 1) for k, v in st.rates_hz.items()} if st else {},
            }
        )
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print(f"no live services on rig {bus.rig}")
        return 1
    header = f"{'SERVICE':<12} {'INSTANCE':<10} {'STATE':<9} {'HOST':<16} {'PID':>7} {'UP s':>8}  LAST ERROR"
    print(header)
    for r in rows:
        print(
            f"{r['service']:<12} {r['instance']:<10} {r['state']:<9} {r['host'][:16]:<16} "
            f"{r['pid'] or '-':>7} {r['uptime_s'] if r['uptime_s'] is not None else '-':>8}  {r['last_error']}"
        )
    return 0


def cmd_params(args: argparse.Namespace) -> int:
    from drivesim.common.messages import ControlRequest

    service, _, instance = args.target.partition("/")
    values: dict[str, Any] = {}
    for item in args.values:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"expected KEY=VALUE, got {item!r}")
        values[key.strip()] = parse_value(value.strip())
    if args.action == "set" and not values:
        raise ConfigError("params set needs at least one KEY=VALUE")
    op = "params.get" if args.action == "get" else "params.set"
    with tool_bus(args) as bus:
        res = bus.query(
            "control",
            ControlRequest(op=op, args=values, origin="drivesim params"),
            service=service,
            instance=instance or "main",
        )
    if not res.replies:
        print(f"no answer from {service}/{instance or 'main'}" + (f": {res.errors}" if res.errors else ""))
        return 1
    code = 0
    for _key, reply in res.replies:
        if reply.ok:
            print(json.dumps(reply.result, indent=2, sort_keys=True))
        else:
            print(f"refused: {reply.error}", file=sys.stderr)
            code = 1
    return code


def cmd_config(args: argparse.Namespace) -> int:
    from drivesim.common.runtime import build_core
    from drivesim.services.launcher import load_profile
    from drivesim.services.registry import SERVICES, load_core_class

    cfg = load_config(args)
    profile = load_profile(cfg.profile)
    effective = cfg.as_dict()
    # Every service the profile runs, and any the file configures, with defaults filled in.
    names = sorted({p.service for p in profile.processes} | set(cfg.services))
    services: dict[str, Any] = {}
    for name in names:
        if name not in SERVICES:
            raise ConfigError(f"unknown service {name!r}; known: {', '.join(sorted(SERVICES)) or 'none'}")
        services[name] = build_core(load_core_class(name), cfg, "main").params.as_dict()
    effective["services"] = services
    effective["source"] = cfg.source
    if args.json:
        print(json.dumps(effective, indent=2))
    else:
        print(f"# effective configuration (from {cfg.source})")
        print(_to_toml(effective))
    return 0


def _to_toml(data: dict[str, Any]) -> str:
    """Enough TOML for the config: scalars and lists at top, one table per nested dict."""
    lines: list[str] = []

    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, list):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {scalar(x)}" for k, x in v.items()) + " }"
        return json.dumps(str(v))

    def table(prefix: str, d: dict[str, Any]) -> None:
        nested = {k: v for k, v in d.items() if isinstance(v, dict) and v}
        flat = {k: v for k, v in d.items() if k not in nested}
        if prefix and flat:
            lines.append(f"\n[{prefix}]")
        for k, v in flat.items():
            lines.append(f"{k} = {scalar(v)}")
        for k, v in nested.items():
            table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(lines).strip() + "\n"


def cmd_schemas(args: argparse.Namespace) -> int:
    from drivesim.common.messages import MESSAGE_TYPES

    print(json.dumps({cls.versioned_name(): cls.json_schema() for cls in MESSAGE_TYPES}, indent=2, sort_keys=True))
    return 0


def cmd_docs(args: argparse.Namespace) -> int:
    from drivesim.common.reference import write_docs

    written = write_docs(Path(args.write))
    for path in written:
        print(f"updated {path}")
    if not written:
        print("docs are up to date")
    return 0


COMMANDS = {
    "up": cmd_up,
    "run": cmd_run,
    "router": cmd_router,
    "status": cmd_status,
    "params": cmd_params,
    "config": cmd_config,
    "schemas": cmd_schemas,
    "docs": cmd_docs,
}

if __name__ == "__main__":
    main()
