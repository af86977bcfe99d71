"""The `drivesim` command.

    drivesim up [--profile NAME]          start the router and every service of a profile
    drivesim run SERVICE [--connect EP]    run one service (e.g. on the platform's box)
    drivesim status                        list live services and their status
    drivesim graph [--profile NAME]        who publishes and reads each key, on which host
    drivesim params get|set SERVICE ...    read or change a service's parameters
    drivesim config show                   print the effective rig configuration
    drivesim schemas                       print the message JSON Schemas
    drivesim docs                          regenerate the generated parts of docs/
    drivesim router                        run the rig's Zenoh router alone

Every command that talks to the rig takes --config FILE (or $DRIVESIM_CONFIG), --rig NAME and
--router ENDPOINT, before or after the command word (`drivesim --config rig.toml status`);
with none of them you get the embedded single-machine defaults.

Exit codes (README.md, "Exit codes"): 0 done; 1 the command ran and the answer is no (nothing
live, no answer, a refusal, a failed check); 2 bad input (arguments, the rig file, a file that
is missing or not what it should be, a part of drivesim this install left out); 3 an unexpected
error (a bug: --log DEBUG shows the traceback); 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drivesim.common.config import ConfigError, RigConfig, resolve_rig_relative_files
from drivesim.common.logs import setup_logging
from drivesim.common.topics import check_name
from drivesim.common.version import VERSION
from drivesim.services.toolkit import (
    RIG_OPTIONS,
    Parser,
    check_service_tables,
    checked_overrides,
    load_config,
    parse_value,
    rig_options,
    tool_bus,
    unreachable,
)

# Modules that add their own commands: each has register(subparsers, rig_options) and sets
# `func` on its parsers with set_defaults(func=handler); handler(args) returns an exit code.
EXTENSIONS: list[str] = [
    "drivesim.services.input.calibrate",
    "drivesim.services.recorder.cli",
    "drivesim.services.simulate",
    "drivesim.services.platform.cli",
    "drivesim.services.cueing.analyze_cli",
    "drivesim.services.demo",
    "drivesim.services.certs",
    "drivesim.services.viewer.cli",
]

# Which commands each of those modules adds, with their one-line help: only the module of the
# command being run is imported, so building the parser loads no numpy, cryptography or
# matplotlib (the box by the seat installs none of them; tests/test_cli.py checks both).
# A module of EXTENSIONS missing here is imported for every command.
LAZY_COMMANDS: dict[str, tuple[str, str]] = {
    "input": ("drivesim.services.input.calibrate", "input devices: calibrate a wheel, list devices"),
    "inspect": (
        "drivesim.services.recorder.cli",
        "what a recording holds: channels, counts, rates, duration, gaps",
    ),
    "recover": ("drivesim.services.recorder.cli", "rebuild a recording cut off by a crash into a valid MCAP"),
    "replay": ("drivesim.services.recorder.cli", "republish a recording onto a live rig with its original timing"),
    "export": ("drivesim.services.recorder.cli", "a recording as JSON MCAP (Foxglove) and/or one CSV per key"),
    "experiment": (
        "drivesim.services.simulate",
        "run a participant's session (operator console) or report results",
    ),
    "platform": ("drivesim.services.platform.cli", "operate the motion platform (arm, park, e-stop, tune, emulate)"),
    "cueing": ("drivesim.services.platform.cli", "choose which cueing instance the platform follows"),
    "analyze": (
        "drivesim.services.cueing.analyze_cli",
        "motion-cueing fidelity of a recording: report, metrics JSON, plots",
    ),
    "demo": (
        "drivesim.services.demo",
        "run a short study session on this machine (every service, emulated platform, scripted driver)",
    ),
    "certs": ("drivesim.services.certs", "make and check the rig's lab CA and certificates (mutual TLS)"),
    "view": ("drivesim.services.viewer.cli", "serve the operator's live view and the driver's view as web pages"),
}

# The extra of pyproject.toml that brings a package a lean install leaves out.
EXTRA_OF_PACKAGE = {
    "numpy": "pc",
    "mcap": "pc",
    "tqdm": "pc",
    "sdl2": "pc",
    "matplotlib": "reports",
    "cryptography": "certs",
    "viser": "viewer",
    "websockets": "viewer",
    "prompt_toolkit": "pc",
    "foxglove": "foxglove",
    "pylsl": "lsl",
}

# ...and for a command whose packages several extras bring, the one that brings all it needs.
EXTRA_OF_COMMAND = {"analyze": "reports", "view": "viewer", "certs": "certs"}

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def log_level(text: str) -> str:
    level = text.upper()
    if level not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a log level; one of {', '.join(LOG_LEVELS)}")
    return level


def missing_package_hint(exc: ModuleNotFoundError, command: str | None) -> str:
    """What to install when a lean install lacks a package a command needs."""
    package = (exc.name or "").split(".")[0]
    extra = EXTRA_OF_PACKAGE.get(package)
    if extra is not None:
        extra = EXTRA_OF_COMMAND.get(command or "", extra)
    if extra is None:
        return f"cannot import {exc.name!r}: {exc}"
    return (
        f"this needs {package}, which this install leaves out (a lean install, docs/box.md); "
        f"install it with: pip install 'drivesim[{extra}]'"
    )


def chosen_command(argv: Sequence[str]) -> str | None:
    """The command word of a command line (the first word that is not a global option)."""
    words = iter(argv)
    for word in words:
        if word == "--log" or word in RIG_OPTIONS:
            next(words, None)
        elif not word.startswith("-"):
            return word
    return None


def hoist_rig_options(argv: Sequence[str]) -> list[str]:
    """The command line with rig options given before the command word moved to its end (before
    a ``--``), where the command's own parser, the one that knows them, reads them."""
    head: list[str] = []
    moved: list[str] = []
    words = list(argv)
    i = 0
    while i < len(words) and (words[i].startswith("-") or (i > 0 and words[i - 1] == "--log")):
        word = words[i]
        if word in RIG_OPTIONS:
            moved += words[i : i + 2]
            i += 2
            continue
        if word.split("=", 1)[0] in RIG_OPTIONS:
            moved.append(word)
        else:
            head.append(word)
        i += 1
    rest = words[i:]
    if not moved or not rest:
        return list(argv)  # nothing to move, or no command to move it to (argparse says what is wrong)
    cut = rest.index("--") if "--" in rest else len(rest)
    return [*head, *rest[:cut], *moved, *rest[cut:]]


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The whole parser. With ``argv`` only the module of the command it names is imported;
    the other extension commands are listed with their help and nothing else."""
    parser = Parser(
        prog="drivesim",
        description="Research driving simulator: services over Zenoh (input, physics, cueing, platform, "
        "experiment, recorder).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run 'drivesim COMMAND --help' for a command's options.",
    )
    parser.add_argument("--version", action="version", version=f"drivesim {VERSION}")
    parser.add_argument(
        "--log",
        metavar="LEVEL",
        type=log_level,
        help="log level (DEBUG, INFO, WARNING, ERROR); default $DRIVESIM_LOG or INFO",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("up", help="start the router and every service of a profile (Ctrl-C stops all)")
    p.add_argument(
        "--profile", help="profile name in deploy/profiles or a profile file (default: the rig's, 'embedded')"
    )
    p.add_argument("--host", default="local", help="start only this host's part of the profile (default: local)")
    rig_options(p)

    p = sub.add_parser("graph", help="the dataflow of a profile: who publishes and reads each key, on which host")
    p.add_argument(
        "--profile", help="profile name in deploy/profiles or a profile file (default: the rig's, 'embedded')"
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    rig_options(p)

    p = sub.add_parser("run", help="run one service in this process")
    p.add_argument("service", nargs="?", help="service name (see 'drivesim run --list') or module:Class")
    p.add_argument("--list", action="store_true", help="list the registered services and exit")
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

    p = sub.add_parser(
        "status",
        help="list live services (from liveliness) with their status",
        description="Exit code 1 when no service is live (with or without --json).",
    )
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
    p.add_argument("--json", action="store_true", help="print JSON (the TOML output is itself a rig file)")
    rig_options(p)

    p = sub.add_parser("schemas", help="print the JSON Schema of every message type")

    p = sub.add_parser("docs", help="regenerate the key/message table and schemas in docs/ from the registry")
    p.add_argument("--write", metavar="DOCS_DIR", default="docs", help="the docs folder (default: ./docs)")

    wanted = chosen_command(argv) if argv is not None else None
    lazy_modules = {module for module, _help in LAZY_COMMANDS.values()}
    for module_name in EXTENSIONS:
        if module_name not in lazy_modules:
            importlib.import_module(module_name).register(sub, rig_options)
    for module_name in dict.fromkeys(module for module, _help in LAZY_COMMANDS.values()):
        if argv is None or LAZY_COMMANDS.get(wanted or "", ("",))[0] == module_name:
            importlib.import_module(module_name).register(sub, rig_options)
    for name, (_module, help_text) in LAZY_COMMANDS.items():
        if name not in sub.choices:
            sub.add_parser(name, help=help_text, add_help=False)  # listed only: never the one parsed
    return parser


def main(argv: Sequence[str] | None = None) -> None:
    sys.exit(run_command(list(sys.argv[1:] if argv is None else argv)))


def run_command(argv: list[str]) -> int:
    """Parse and run one command line; every error a user can cause is one line on stderr."""
    argv = hoist_rig_options(argv)
    try:
        args = build_parser(argv).parse_args(argv)
    except ModuleNotFoundError as exc:  # the command's module needs an extra this install lacks
        command = chosen_command(argv)
        print(f"drivesim {command}: {missing_package_hint(exc, command)}", file=sys.stderr)
        return 2
    env_level = os.environ.get("DRIVESIM_LOG", "")
    if args.log is None and env_level and env_level.upper() not in LOG_LEVELS:
        print(f"drivesim: $DRIVESIM_LOG: {env_level!r} is not a log level; one of {', '.join(LOG_LEVELS)}",
              file=sys.stderr)  # fmt: skip
        return 2
    setup_logging(f"drivesim-{args.command}", args.log)
    try:
        handler = getattr(args, "func", None) or COMMANDS[args.command]
        return int(handler(args))
    except ConfigError as exc:
        print(f"drivesim: {exc}", file=sys.stderr)
        return 2
    except LookupError as exc:
        cause = exc.__context__  # a service's module that needs a package this install lacks
        if isinstance(cause, ModuleNotFoundError) and (cause.name or "").split(".")[0] in EXTRA_OF_PACKAGE:
            print(f"drivesim {args.command}: {missing_package_hint(cause, args.command)}", file=sys.stderr)
        else:
            print(f"drivesim: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        print(f"drivesim {args.command}: {missing_package_hint(exc, args.command)}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file or folder named on the command line (or in the rig file)
        where = f": {exc.filename}" if exc.filename else ""
        print(f"drivesim {args.command}: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        if logging.getLogger().isEnabledFor(logging.DEBUG):
            raise
        text = str(exc).splitlines()[0] if str(exc) else ""
        print(
            f"drivesim {args.command}: unexpected {type(exc).__name__}: {text} "
            "(a bug: run with --log DEBUG for the traceback, and report it)",
            file=sys.stderr,
        )
        return 3


# ---------------------------------------------------------------- commands


def cmd_up(args: argparse.Namespace) -> int:
    from drivesim.services.deploy_profiles import load_deploy_profile
    from drivesim.services.launcher import Launcher

    cfg = load_config(args)
    profile = load_deploy_profile(args.profile or cfg.profile)
    check_service_tables(cfg, also=[p.service for p in profile.processes])
    return Launcher(profile, cfg, args.config, host=args.host).run()


def cmd_graph(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from drivesim.services.dataflow import dataflow, render
    from drivesim.services.deploy_profiles import load_deploy_profile

    profile = load_deploy_profile(args.profile or load_config(args).profile)
    if args.json:
        print(json.dumps([{**asdict(f), "unpublished": f.unpublished} for f in dataflow(profile)], indent=2))
    else:
        print(render(profile))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from drivesim.common.bus import Bus
    from drivesim.common.clock import SystemClock, tighten_timer_slack
    from drivesim.common.runtime import build_core, run_core
    from drivesim.services.registry import load_core_class

    if args.list:
        from drivesim.services.registry import SERVICES as registered

        for name, path in sorted(registered.items()):
            print(f"{name:<12} {path}")
        return 0
    if not args.service:
        raise ConfigError("name a service (drivesim run --list shows them) or give module:Class", "run")
    tighten_timer_slack()  # before any thread starts, so all of them inherit it
    cfg = load_config(args)
    core_cls = load_core_class(args.service)
    check_service_tables(cfg, also=[core_cls.service])
    overrides = checked_overrides(core_cls, cfg, args.set)
    try:
        check_name(args.instance, "instance")
    except ValueError as exc:
        raise ConfigError(str(exc), "--instance") from None
    core = build_core(core_cls, cfg, args.instance, overrides)
    setup_logging(f"{core.service}/{core.instance}", args.log, background=True)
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
                "summary": str(st.detail.get("summary", "")) if st else "",  # e.g. a telemetry source and its rate
                "rates_off": rates_off(st.detail) if st else [],
                "detail": st.detail if st else {},
            }
        )
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0 if rows else 1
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
        if r["summary"]:
            print(f"{'':<12} {r['summary']}")
        for line in r["rates_off"]:
            print(f"{'':<12} RATE OFF {line}")
    return 0


def rates_off(detail: dict[str, Any]) -> list[str]:
    """A status's published keys whose measured rate is off the registry's (runtime.topic_rates
    judged it), one line each: the key, the measured and the declared rate."""
    rates = detail.get("rates")
    if not isinstance(rates, dict):
        return []  # a service from before the status carried the rates
    return [
        f"{key}: {entry.get('measured_hz', 0.0):g} Hz measured, {entry.get('declared_hz', 0.0):g} Hz in the registry"
        for key, entry in sorted(rates.items())
        if isinstance(entry, dict) and entry.get("off") is True
    ]


def cmd_params(args: argparse.Namespace) -> int:
    from drivesim.common.messages import ControlRequest

    service, _, instance = args.target.partition("/")
    try:
        check_name(service, "service")
        check_name(instance or "main", "instance")
    except ValueError as exc:
        raise ConfigError(str(exc), args.target) from None
    values: dict[str, Any] = {}
    for item in args.values:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"expected KEY=VALUE, got {item!r}")
        values[key.strip()] = parse_value(value.strip())
    if args.action == "get" and values:
        raise ConfigError("params get takes no KEY=VALUE (did you mean params set?)")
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
    from drivesim.services.deploy_profiles import load_deploy_profile
    from drivesim.services.registry import load_core_class

    cfg = load_config(args)
    profile = load_deploy_profile(cfg.profile)
    check_service_tables(cfg, also=[p.service for p in profile.processes])
    # Every service the profile runs, and any the file configures, with defaults filled in.
    names = sorted({p.service for p in profile.processes if not p.core} | set(cfg.services))
    services: dict[str, Any] = {}
    for name in names:
        try:
            core_cls = load_core_class(name)
        except LookupError:
            services[name] = cfg.service_table(name)  # a lab's own core, by module:Class in the profile
            continue
        services[name] = build_core(core_cls, cfg, "main").params.as_dict()
    # A relative path the file did not set (a default such as the recorder's ./runs/) is relative
    # to where drivesim starts; written out absolute, the output means the same wherever it is saved.
    resolve_rig_relative_files(services, Path.cwd())
    effective = effective_rig(cfg, services)
    if args.json:
        print(json.dumps({**effective, "source": cfg.source}, indent=2))
    else:
        print(f"# effective configuration (from {cfg.source}); a rig file as it stands")
        print(to_toml(effective), end="")
    return 0


def effective_rig(cfg: RigConfig, services: dict[str, Any]) -> dict[str, Any]:
    """The configuration as a rig file's tables: read back, it gives the same configuration."""
    zenoh = cfg.as_dict()["zenoh"]
    if not zenoh["certs"]:
        del zenoh["certs"]  # an empty folder is not a valid value in a rig file: absent is unsecured
    return {
        "rig": cfg.rig,
        "profile": cfg.profile,
        "zenoh": zenoh,
        "hosts": dict(cfg.hosts),
        "services": services,
    }


def to_toml(data: dict[str, Any]) -> str:
    import tomli_w

    return tomli_w.dumps(data)


def cmd_schemas(args: argparse.Namespace) -> int:
    from drivesim.common.messages import MESSAGE_TYPES

    print(json.dumps({cls.versioned_name(): cls.json_schema() for cls in MESSAGE_TYPES}, indent=2, sort_keys=True))
    return 0


def cmd_docs(args: argparse.Namespace) -> int:
    from drivesim.common.reference import write_docs

    folder = Path(args.write)
    if not folder.is_dir():
        raise ConfigError(f"no such folder: {folder} (run from the repository, or name the docs folder)", "--write")
    written = write_docs(folder)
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
    "graph": cmd_graph,
    "params": cmd_params,
    "config": cmd_config,
    "schemas": cmd_schemas,
    "docs": cmd_docs,
}

if __name__ == "__main__":
    main()
