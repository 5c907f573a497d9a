"""The `visemesh` command line: run, status, explain, clean, and the commands plugged in through
the ``visemesh.commands`` entry points (demo, visemes).

Heavy modules (dask, numpy, the stages) are imported only by the command that needs them, so
`visemesh --help` answers at once. Expected errors print one line, exit 2 for bad usage or input
and 1 for a failed stage; `-v` adds the traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

COMMANDS_GROUP = "visemesh.commands"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    args.workspace = Path(getattr(args, "workspace", None) or "workspace")
    args.verbose = getattr(args, "verbose", 0) or 0
    if not hasattr(args, "handler"):
        parser.print_help()
        return 2
    configure_logging(args.verbose)
    from .errors import PipelineError

    try:
        return int(args.handler(args) or 0)
    except PipelineError as exc:
        if args.verbose:
            import traceback

            traceback.print_exc()
        print(f"visemesh: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("visemesh: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`visemesh status S | head`): stop quietly, as `cat` would.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def configure_logging(verbose: int) -> None:
    import logging

    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


class Parser(argparse.ArgumentParser):
    """argparse with the house's error form: one line, exit 2 (argparse prints the usage
    first, two lines and more)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        # "visemesh: error:" whatever the subcommand, as every other refusal starts.
        self.exit(2, f"visemesh: error: {message}; see {self.prog} --help\n")


def count(text: str) -> int:
    """-j N: a whole number of at least 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: must be 1 or more")
    return value


def seconds(text: str) -> float:
    """--wait S: a finite number of seconds, 0 or more."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text}: must be 0 or more seconds")
    return value


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    common = Parser(add_help=False)
    common.add_argument(
        "--workspace",
        type=Path,
        default=argparse.SUPPRESS,
        metavar="DIR",
        help="workspace folder (cache, runs, out); default ./workspace",
    )
    common.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=argparse.SUPPRESS,
        help="log more, and show tracebacks",
    )
    common.add_argument(
        "--pipeline",
        default=argparse.SUPPRESS,
        metavar="MODULE:ATTR",
        help="the Pipeline to run (default: the visemesh.stages entry point)",
    )
    parser = Parser(
        prog="visemesh",
        parents=[common],
        description="Lip-synced, textured 3D talking faces from per-viseme scans, photos and speech.",
    )
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", parser_class=Parser)

    def session_command(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, parents=[common], help=help_text, description=help_text)
        p.add_argument("session", type=Path, help="session folder (with session.toml)")
        return p

    p = session_command("run", "run a session's stages, reusing what is cached")
    p.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="STAGE",
        help="run STAGE and what it needs (repeatable)",
    )
    p.add_argument(
        "--force",
        action="append",
        default=[],
        metavar="STAGE",
        help="re-run STAGE (or STAGE[item]) even if cached (repeatable)",
    )
    p.add_argument(
        "--recapture",
        action="store_true",
        help="take every scan again from the device; earlier takes are kept under scans/takes/",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="a stage that falls back (phones spread evenly, say) fails instead of warning",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        dest="overrides",
        metavar="STAGE.PARAM=VALUE",
        help="override a stage parameter (repeatable)",
    )
    p.add_argument(
        "-j",
        "--jobs",
        type=count,
        default=None,
        metavar="N",
        help="parallel tasks (default: the CPU count)",
    )
    p.add_argument(
        "--scheduler",
        default="threads",
        help="sync | threads | processes | local-cluster | tcp://host:port",
    )
    p.add_argument(
        "--wait",
        type=seconds,
        default=0.0,
        metavar="SECONDS",
        help="wait this long for another run's workspace lock",
    )
    p.set_defaults(handler=cmd_run)
    p = session_command("status", "per stage: cached, stale (why) or missing")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        dest="overrides",
        metavar="STAGE.PARAM=VALUE",
        help="as for run",
    )
    p.set_defaults(handler=cmd_status)
    p = session_command("explain", "what a stage's key is made of, and what changed")
    p.add_argument("stage", help="stage name")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        dest="overrides",
        metavar="STAGE.PARAM=VALUE",
        help="as for run",
    )
    p.set_defaults(handler=cmd_explain)
    p = session_command("clean", "remove this session's cache entries and published outputs")
    p.add_argument(
        "--keep-latest", action="store_true", help="keep the entries of the latest run and out/"
    )
    p.add_argument(
        "--discard-captures",
        action="store_true",
        help="also remove cache entries that hold captures found nowhere else "
        "(made before scans were kept in the session folder)",
    )
    p.set_defaults(handler=cmd_clean)
    add_plugin_commands(sub, common, argv)
    return parser


def add_plugin_commands(sub: Any, common: argparse.ArgumentParser, argv: list[str]) -> None:
    """Load only the plugin the command line names; list the others by name."""
    from importlib.metadata import entry_points

    plugins = {ep.name: ep for ep in entry_points(group=COMMANDS_GROUP)}
    chosen = first_positional(argv)
    for name in sorted(plugins):
        if name == chosen:
            plugins[name].load()(sub)
            p = sub.choices.get(name)
            if p is not None:
                for action in common._actions:
                    if action.option_strings and not any(
                        o in p._option_string_actions for o in action.option_strings
                    ):
                        p._add_action(action)
        else:
            sub.add_parser(name, help=f"(see visemesh {name} --help)", add_help=False)


def first_positional(argv: list[str]) -> str | None:
    takes_value = {"--workspace", "--pipeline"}
    skip = False
    for arg in argv:
        if skip:
            skip = False
        elif arg in takes_value:
            skip = True
        elif not arg.startswith("-"):
            return arg
    return None


# -- handlers ---------------------------------------------------------------------------------


def workspace_of(args: argparse.Namespace) -> Any:
    from .workspace import Workspace

    return Workspace(args.workspace)


def cmd_run(args: argparse.Namespace) -> int:
    from . import engine
    from .params import parse_overrides

    overrides = parse_overrides(args.overrides)
    display = Display(sys.stdout)
    report = engine.run(
        args.session,
        workspace_of(args),
        ref=getattr(args, "pipeline", None),
        only=args.only,
        force=args.force,
        recapture=args.recapture,
        overrides=overrides,
        scheduler=args.scheduler,
        jobs=args.jobs,
        wait_s=args.wait,
        on_record=display.record,
        on_start=display.start,
        command=" ".join(["visemesh", *sys.argv[1:]]),
        strict=args.strict,
    )
    display.stop()
    for labels, message, traceback in distinct_errors(report.failed):
        print(f"visemesh: error: {labels}: {message}", file=sys.stderr)
        if args.verbose and traceback:
            print(traceback, file=sys.stderr)
    warnings = [
        (r["label"], w)
        for r in report.records
        for w in r.get("warnings", ())
        if r["status"] != "failed"
    ]
    for label, warning in warnings:
        print(f"visemesh: warning: {label}: {warning}", file=sys.stderr)
    counts = report.counts
    warned = f", {len(warnings)} warning{'s' * (len(warnings) != 1)}" if warnings else ""
    print(
        f"{counts['ran']} ran, {counts['cached']} cached, {counts['failed']} failed, "
        f"{counts['skipped']} skipped{warned} in {report.seconds:.1f}s; outputs in "
        f"{rel(report.out)}; record {rel(report.run_file)}"
    )
    return report.exit_code


def distinct_errors(failed: list[dict]) -> list[tuple[str, str, str | None]]:
    """(the nodes, the message, a traceback) once per distinct message: one full disk or one
    silent range finder fails every node that needs it, and is one problem to fix."""
    grouped: dict[str, list[dict]] = {}
    for record in failed:
        label = record["label"]
        error = record["error"]
        message = error[len(label) + 2 :] if error.startswith(label + ": ") else error
        grouped.setdefault(message, []).append(record)
    out = []
    for message, records in grouped.items():
        labels = [r["label"] for r in records]
        named = ", ".join(labels[:3]) + (f" and {len(labels) - 3} more" if len(labels) > 3 else "")
        out.append((named, message, records[0].get("traceback")))
    return out


def rel(path: Path) -> str:
    try:
        return os.path.relpath(path)
    except ValueError:
        return str(path)


class Display:
    """One line per node; a rich progress bar on a terminal, plain lines otherwise."""

    def __init__(self, stream: Any) -> None:
        self.stream = stream
        self.progress = None
        self.task = None

    def start(self, total: int, known: int) -> None:
        if self.stream.isatty() and total - known > 0:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

            self.progress = Progress(
                "[progress.description]{task.description}",
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                transient=True,
            )
            self.progress.start()
            self.task = self.progress.add_task("stages", total=total, completed=0)

    def record(self, record: dict[str, Any]) -> None:
        line = format_record(record)
        if self.progress is not None:
            self.progress.console.print(line, markup=False, highlight=False)
            self.progress.advance(self.task)
        else:
            print(line, file=self.stream, flush=True)

    def stop(self) -> None:
        if self.progress is not None:
            self.progress.stop()


def format_record(record: dict[str, Any]) -> str:
    key = (record.get("key") or "-")[:8]
    parts = [f"{record['label']:<16}", f"{record['status']:<7}", key]
    if record["status"] == "ran":
        parts.append(f"{record['seconds']:.1f}s")
    if record.get("reason") and record["status"] != "failed":
        parts.append(record["reason"])
    if record["status"] == "failed":
        parts.append(record["error"] or "")
    elif record.get("warnings"):
        parts.append(f"warning: {'; '.join(record['warnings'])}")
    return "  ".join(parts)


def survey_session(args: argparse.Namespace) -> tuple[Any, Any, Any, Any]:
    from . import engine
    from .loader import pipeline_ref
    from .params import parse_overrides
    from .planning import make_plan

    ref = pipeline_ref(getattr(args, "pipeline", None))
    plan = make_plan(ref, args.session, overrides=parse_overrides(args.overrides))
    workspace = workspace_of(args)
    state = workspace.load_state(plan.session.folder)
    known, to_run = engine.survey(plan, workspace, state, set(), False, "sync", 1, quarantine=False)
    return plan, state, known, to_run


def cmd_status(args: argparse.Namespace) -> int:
    from .planning import changes

    plan, state, known, to_run = survey_session(args)
    for node in plan.nodes:
        label = node.label
        if label in known:
            warnings = known[label].get("warnings") or []
            note = f"  warning: {'; '.join(warnings)}" if warnings else ""
            print(f"{label:<16}  cached   {known[label]['key'][:8]}{note}")
            continue
        spec = to_run[label]
        if spec.get("acquire"):
            where = rel(Path(next(iter(spec["acquire"].values()))))
            how = "recovered from the cache" if spec.get("recover") else "taken from the device"
            print(f"{label:<16}  missing  -         {where} is to be {how}")
        elif "planned_material" in spec:
            why = spec.get("note") or "; ".join(changes(spec["previous"], spec["planned_material"]))
            status = "missing" if spec["previous"] is None else "stale"
            print(f"{label:<16}  {status:<7}  {spec['planned_key'][:8]}  {why}")
        else:
            waits = [u for u in node.upstream if u not in known]
            print(f"{label:<16}  stale    -         waits on {', '.join(waits)}")
    return 0


def cmd_explain(args: argparse.Namespace) -> int:
    import json

    from .errors import InputError
    from .planning import changes

    plan, state, known, to_run = survey_session(args)
    nodes = [n for n in plan.nodes if n.stage.name == args.stage]
    if not nodes:
        raise InputError(
            f"explain {args.stage}: no such stage; stages are "
            f"{', '.join(dict.fromkeys(n.stage.name for n in plan.nodes))}"
        )
    for node in nodes:
        label = node.label
        record = known.get(label)
        spec = to_run.get(label, {})
        material = record["material"] if record else spec.get("planned_material")
        previous = state["nodes"].get(label, {}).get("material")
        if material is None:
            waits = [u for u in node.upstream if u not in known]
            if spec.get("acquire"):
                print(
                    f"{label}: key not known until its take is written to "
                    f"{rel(Path(next(iter(spec['acquire'].values()))))}"
                )
            else:
                print(f"{label}: key not known until {', '.join(waits)} run")
            continue
        key = record["key"] if record else spec["planned_key"]
        print(f"{label}: key {key} ({'cached' if record else 'not in the cache'})")
        print(json.dumps(material, sort_keys=True, indent=2))
        for warning in (record or {}).get("warnings") or []:
            print(f"  warning: {warning}")
        if previous is None:
            print("  since last run: never run for this session")
        elif previous == material:
            print("  since last run: nothing changed")
        else:
            for change in changes(previous, material):
                print(f"  since last run: {change}")
    return 0


def cmd_clean(args: argparse.Namespace) -> int:
    import json
    import shutil

    from .cache import MANIFEST, entry_id
    from .loader import load_pipeline, pipeline_ref
    from .session import load_session

    workspace = workspace_of(args)
    pipeline = load_pipeline(pipeline_ref(getattr(args, "pipeline", None)))
    session = load_session(args.session, pipeline.session_schema)
    removed = freed = 0
    with workspace.locked():
        state = workspace.load_state(session.folder)
        mine = set(state.get("history", {}))
        latest = {entry_id(n["material"]["stage"], n["key"]) for n in state["nodes"].values()}
        others = set()
        for other in workspace.all_states():
            if other.get("session") != str(session.folder):
                others |= {
                    entry_id(n["material"]["stage"], n["key"])
                    for n in other.get("nodes", {}).values()
                }
        doomed = mine - others - (latest if args.keep_latest else set())
        captures = []
        for entry in sorted(doomed):
            path = workspace.cache.root / entry
            try:
                material = json.loads((path / MANIFEST).read_text(encoding="utf-8"))["material"]
            except (OSError, ValueError, KeyError, TypeError):
                material = {}
            # An entry keyed by its session rather than by input files holds what a source
            # read from the world: the only copy of it.
            if material.get("session") and not args.discard_captures:
                captures.append(entry)
                continue
            if path.is_dir():
                freed += sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
                shutil.rmtree(path)
                removed += 1
        doomed -= set(captures)
        if args.keep_latest or captures:
            state["history"] = {
                k: v for k, v in state.get("history", {}).items() if k not in doomed
            }
            workspace.save_state(session.folder, state)
        else:
            workspace.state_path(session.folder).unlink(missing_ok=True)
        if not args.keep_latest:
            workspace.unpublish(session.name)
    kept = len(mine) - removed - len(captures)
    print(
        f"removed {removed} cache entries ({freed / 1e6:.1f} MB); kept {kept} "
        f"({'latest run or ' if args.keep_latest else ''}shared with other sessions)"
    )
    if captures:
        labels = ", ".join(state["history"].get(e, e) for e in captures[:4])
        more = f" and {len(captures) - 4} more" if len(captures) > 4 else ""
        print(
            f"visemesh: warning: kept {len(captures)} cache entries that hold captures found "
            f"nowhere else ({labels}{more}); pass --discard-captures to remove them too",
            file=sys.stderr,
        )
    return 0
