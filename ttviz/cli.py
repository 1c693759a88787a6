"""The `ttviz` command line: tyro subcommands, each one frozen config dataclass and one runner function.

Config dataclasses live in light modules (no mujoco/viser import at module level) so that `ttviz --help` is fast;
runners are imported only when their subcommand runs. A subcommand is listed here only once it works.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import io
import operator
import re
import sys
from dataclasses import dataclass
from typing import Annotated, Any

import tyro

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
    from ttviz.bench.knots import BenchKnotsConfig
    from ttviz.bench.registration import BenchRegistrationConfig
    from ttviz.bench.rollout import BenchRolloutConfig
    from ttviz.bench.ropefit import BenchRopeFitConfig
    from ttviz.bench.sim import BenchSimConfig
    from ttviz.demos_cli import DemosGenerateConfig, DemosVerifyConfig, TasksGenerateConfig
    from ttviz.engine.config import RunConfig
    from ttviz.scan.command import TransferConfig

    return {
        "demos": {
            "generate": Command(DemosGenerateConfig, "ttviz.demos_cli:run_demos_generate", "record expert demos"),
            "verify": Command(DemosVerifyConfig, "ttviz.demos_cli:run_demos_verify", "replay demos, check knots"),
        },
        "tasks": {"generate": Command(TasksGenerateConfig, "ttviz.demos_cli:run_tasks_generate", "SPEC §6 states")},
        "view": Command(ViewConfig, "ttviz.app.app:main", "inspection app (viser): registrations, warps, rollouts"),
        "figure": {"fig4": Command(FigureFig4Config, "ttviz.app.figure:main", "the paper's Fig. 4, four warps (PNG)")},
        "transfer": Command(TransferConfig, "ttviz.scan.command:main", "scan file in, warped trajectory file out"),
        "run": Command(RunConfig, "ttviz.engine.runner:main", "the paper's experiment: bootstrap, evaluate, summarise"),
        "bench": {
            "knots": Command(BenchKnotsConfig, "ttviz.bench.knots:main", "ms per knot_determinant, 50-500 nodes"),
            "sim": Command(BenchSimConfig, "ttviz.bench.sim:main", "rope simulator steps/s and real-time factor"),
            "rollout": Command(BenchRolloutConfig, "ttviz.bench.rollout:main", "attempts per hour, 1 and 2 workers"),
            "ropefit": Command(BenchRopeFitConfig, "ttviz.bench.ropefit:main", "ropes fitted to clouds: right/wrong"),
            "registration": Command(
                BenchRegistrationConfig, "ttviz.bench.registration:main", "TPS-RPM ms per fit, library fits/s"
            ),
        },
    }


def _union(tree: dict[str, Any]) -> tuple[Any, dict[type, Command]]:
    members: list[Any] = []
    runners: dict[type, Command] = {}
    for name, node in tree.items():
        if isinstance(node, Command):
            members.append(Annotated[node.config, tyro.conf.subcommand(name, description=node.help)])
            runners[node.config] = node
        else:
            sub_union, sub_runners = _union(node)
            helps = ", ".join(node)
            members.append(Annotated[sub_union, tyro.conf.subcommand(name, description=f"subcommands: {helps}")])
            runners.update(sub_runners)
    if len(members) == 1:
        # tyro needs a Union to show subcommands; a lone member is paired with a hidden one so its name appears.
        members.append(Annotated[_NoCommand, tyro.conf.Suppress])
    return functools.reduce(operator.or_, members), runners


@dataclass(frozen=True)
class _NoCommand:
    pass


_BOX = re.compile(r"[│╭╮╰╯─━]+")


def _one_line(stderr_text: str) -> str:
    """Condense tyro's boxed error panel into one line."""
    lines = [_BOX.sub(" ", ln).strip() for ln in stderr_text.splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith(("usage:", "For full helptext"))]
    # A panel's title usually repeats as the start of its first line: keep only the longer one.
    lines = [ln for i, ln in enumerate(lines) if not any(o.startswith(ln) and o != ln for o in lines[i + 1 :])]
    text = " ".join(dict.fromkeys(lines))
    return re.sub(r"\s+", " ", text) or "invalid invocation"


def main(argv: list[str] | None = None) -> int:
    """Parse `argv`, run the chosen subcommand, and return the process exit status."""
    args = sys.argv[1:] if argv is None else argv
    tree = _commands()
    if not tree:
        print("ttviz: no subcommands are available yet", file=sys.stderr)
        return 2
    union, runners = _union(tree)
    wants_help = any(a in ("-h", "--help") for a in args)
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(sys.stderr if wants_help else captured):
            config = tyro.cli(union, args=args, prog="ttviz")
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 2
        if code != 0:
            print(f"ttviz: error: {_one_line(captured.getvalue())} (see `ttviz --help`)", file=sys.stderr)
            return 2
        return 0
    command = runners[type(config)]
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
