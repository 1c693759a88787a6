"""The `ttviz` command line: tyro subcommands, each one frozen config dataclass and one runner function.

Config dataclasses live in light modules (no mujoco/viser import at module level) so that `ttviz --help` is fast;
runners are imported only when their subcommand runs. Help is tyro's; a rejected command line becomes one line
built from the command tree (`_diagnose`), like every user error.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import sys
from collections.abc import Iterator
from dataclasses import MISSING, Field, dataclass, fields
from typing import Any, get_type_hints

import tyro
from tyro.extras import SubcommandApp

from ttviz.errors import TtvizError


@dataclass(frozen=True)
class Command:
    """config: the frozen dataclass tyro builds; runner: "module:function" called with it; help: one line."""

    config: type
    runner: str
    help: str


def _commands() -> dict[str, Command | dict[str, Command]]:
    """Every working subcommand; nested dicts are second-level subcommands (`ttviz bench registration`)."""
    from ttviz.app.config import FigureFig4Config, ViewConfig
    from ttviz.bench.app import BenchAppConfig
    from ttviz.bench.correspondence import BenchCorrespondenceConfig
    from ttviz.bench.faults import BenchFaultsConfig
    from ttviz.bench.knots import BenchKnotsConfig
    from ttviz.bench.memory import BenchMemoryConfig
    from ttviz.bench.registration import BenchRegistrationConfig
    from ttviz.bench.rollout import BenchRolloutConfig
    from ttviz.bench.ropefit import BenchRopeFitConfig
    from ttviz.bench.selection import BenchSelectionConfig
    from ttviz.bench.sim import BenchSimConfig
    from ttviz.bench.snapshots import BenchSnapshotsConfig
    from ttviz.bench.stability import BenchStabilityConfig
    from ttviz.bench.transfer import BenchTransferConfig
    from ttviz.demos_cli import DemosCountsConfig, DemosGenerateConfig, DemosVerifyConfig, TasksGenerateConfig
    from ttviz.engine.config import ExplainConfig, ReportConfig, RunConfig
    from ttviz.scan.command import TransferConfig

    return {
        "demos": {
            "generate": Command(DemosGenerateConfig, "ttviz.demos_cli:run_demos_generate", "record expert demos"),
            "verify": Command(DemosVerifyConfig, "ttviz.demos_cli:run_demos_verify", "replay demos, check knots"),
            "counts": Command(DemosCountsConfig, "ttviz.demos_cli:run_demos_counts", "add originals' cell counts"),
        },
        "tasks": {"generate": Command(TasksGenerateConfig, "ttviz.demos_cli:run_tasks_generate", "SPEC §6 states")},
        "view": Command(ViewConfig, "ttviz.app.app:main", "inspection app (viser): registrations, warps, rollouts"),
        "figure": {"fig4": Command(FigureFig4Config, "ttviz.app.figure:main", "the paper's Fig. 4, four warps (PNG)")},
        "transfer": Command(TransferConfig, "ttviz.scan.command:main", "scan file in, warped trajectory file out"),
        "run": Command(RunConfig, "ttviz.engine.command:main", "bootstrap, evaluate, summarise (Fig. 3)"),
        "report": Command(ReportConfig, "ttviz.engine.report:main", "a run paired with its baseline, derived entries"),
        "explain": Command(ExplainConfig, "ttviz.engine.explain:main", "one attempt step by step, recomputed"),
        "bench": {
            "knots": Command(BenchKnotsConfig, "ttviz.bench.knots:main", "ms per knot_determinant, 50-500 nodes"),
            "app": Command(BenchAppConfig, "ttviz.bench.app:main", "app redraw ms per selection change, playback fps"),
            "sim": Command(BenchSimConfig, "ttviz.bench.sim:main", "rope simulator steps/s and real-time factor"),
            "rollout": Command(BenchRolloutConfig, "ttviz.bench.rollout:main", "attempts per hour, 1 and 2 workers"),
            "ropefit": Command(BenchRopeFitConfig, "ttviz.bench.ropefit:main", "ropes fitted to clouds: right/wrong"),
            "memory": Command(BenchMemoryConfig, "ttviz.bench.memory:main", "driver and worker RSS over N attempts"),
            "transfer": Command(BenchTransferConfig, "ttviz.bench.transfer:main", "baseline outcomes by cause"),
            "selection": Command(
                BenchSelectionConfig, "ttviz.bench.selection:main", "short-listed vs exhaustive selection by size"
            ),
            "stability": Command(
                BenchStabilityConfig, "ttviz.bench.stability:main", "outcomes: the state's or the noise's (by stage)"
            ),
            "snapshots": Command(
                BenchSnapshotsConfig, "ttviz.bench.snapshots:main", "a set's snapshots: shared vs separate steps"
            ),
            "faults": Command(BenchFaultsConfig, "ttviz.bench.faults:main", "a run with workers killed vs undisturbed"),
            "registration": Command(
                BenchRegistrationConfig, "ttviz.bench.registration:main", "TPS-RPM ms per fit, library fits/s"
            ),
            "correspondence": Command(
                BenchCorrespondenceConfig, "ttviz.bench.correspondence:main", "material-point error vs ground truth"
            ),
        },
    }


def _app(tree: dict[str, Command | dict[str, Command]]) -> SubcommandApp:
    """tyro's subcommand app over the tree; a command's target is its config class, so parsing returns a config."""
    app = SubcommandApp()
    for name, node in tree.items():
        if isinstance(node, Command):
            app.command(node.config, name=name, help=node.help)
        else:
            app.command(_app(node), name=name, help=f"subcommands: {', '.join(node)}")
    return app


def _runners(tree: dict[str, Command | dict[str, Command]]) -> dict[type, Command]:
    runners: dict[type, Command] = {}
    for node in tree.values():
        runners.update({node.config: node} if isinstance(node, Command) else _runners(node))
    return runners


def _diagnose(tree: dict[str, Command | dict[str, Command]], args: list[str]) -> str:
    """One line saying what is wrong with `args` (tyro rejected them), from the command tree itself."""
    path: list[str] = ["ttviz"]
    node: Command | dict[str, Command | dict[str, Command]] = tree
    rest = list(args)
    while isinstance(node, dict):
        word = rest.pop(0) if rest else None
        if word is None or word not in node:
            got = "no command" if word is None else f"unknown command {word!r}"
            return f"{got} for `{' '.join(path)}`; expected one of: {', '.join(node)}"
        path.append(word)
        node = node[word]
    where = f"`{' '.join(path)}`"
    with contextlib.suppress(SystemExit), _quiet():
        _, unknown = tyro.cli(node.config, args=rest, console_outputs=False, return_unknown_args=True)
        if unknown:
            return f"{where}: unrecognized arguments: {' '.join(unknown)} (see `{' '.join(path)} --help`)"
    hints = get_type_hints(node.config, include_extras=True)
    required = [_usage_name(f.name, hints[f.name]) for f in fields(node.config) if _is_required(f)]
    needs = f"; it needs {', '.join(required)}" if required else ""
    return f"{where}: invalid or missing arguments {' '.join(rest) or '(none)'}{needs} (see `{' '.join(path)} --help`)"


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Discard stderr: tyro 1.0 prints value errors even with console_outputs=False."""
    with contextlib.redirect_stderr(io.StringIO()):
        yield


def _usage_name(name: str, hint: Any) -> str:
    positional = tyro.conf.Positional in getattr(hint, "__metadata__", ())
    return name.upper() if positional else f"--{name.replace('_', '-')}"


def _is_required(f: Field[Any]) -> bool:
    return f.default is MISSING and f.default_factory is MISSING


def main(argv: list[str] | None = None) -> int:
    """Parse `argv`, run the chosen subcommand, and return the process exit status."""
    args = sys.argv[1:] if argv is None else argv
    tree = _commands()
    wants_help = any(a in ("-h", "--help") for a in args)
    try:
        # Help is tyro's; errors are ours (one line), so tyro prints nothing then.
        with contextlib.nullcontext() if wants_help else _quiet():
            config = _app(tree).cli(prog="ttviz", args=args, console_outputs=wants_help)
    except SystemExit as exc:
        if exc.code not in (0, None):
            print(f"ttviz: error: {_diagnose(tree, args)}", file=sys.stderr)
            return 2
        return 0
    command = _runners(tree)[type(config)]
    module, func = command.runner.split(":")
    try:
        result = getattr(importlib.import_module(module), func)(config)
    except TtvizError as exc:
        print(f"ttviz: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ttviz: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


def entry_point() -> None:
    sys.exit(main())
