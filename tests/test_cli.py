"""The command line: help lists subcommands, malformed invocations give one line and exit 2."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass

import pytest

from ttviz import cli
from ttviz.errors import InvalidInputError


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ttviz", *args], capture_output=True, text=True, timeout=120)


def test_help_lists_every_registered_subcommand() -> None:
    proc = _run("--help")
    assert proc.returncode == 0, proc.stderr
    for name in cli._commands():
        assert name in proc.stdout


@pytest.mark.parametrize("args", [["no-such-command"], ["bench", "no-such-benchmark"], ["run", "--no-such-flag"]])
def test_malformed_invocation_prints_one_line_and_exits_2(args: list[str]) -> None:
    proc = _run(*args)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("ttviz: error:")
    assert "Traceback" not in proc.stderr


@dataclass(frozen=True)
class _Config:
    value: int = 1


def failing(_config: _Config) -> int:
    raise InvalidInputError("points: expected an (N, 3) array, got shape (4,)")


def test_user_error_becomes_one_line_exit_2(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setattr(cli, "_commands", lambda: {"only": cli.Command(_Config, f"{__name__}:failing", "fails")})
    assert cli.main(["only", "--value", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["ttviz: error: points: expected an (N, 3) array, got shape (4,)"]


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["no-such-command"], "unknown command 'no-such-command' for `ttviz`; expected one of: demos, tasks, view"),
        (["bench"], "no command for `ttviz bench`; expected one of: "),
        (["run", "--no-such-flag"], "`ttviz run`: unrecognized arguments: --no-such-flag"),
        (["run", "--workers", "two"], "`ttviz run`: invalid or missing arguments --workers two"),
        (["tasks", "generate", "--n", "3"], "it needs --library, --n, --seed, --out"),
        (["demos", "verify"], "it needs PATH"),
    ],
)
def test_rejected_command_line_says_what_is_wrong(args: list[str], says: str, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ttviz: error: ")
    assert says in err
    assert "╭" not in err


def test_parsed_command_line_reaches_its_runner(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[_Config] = []
    monkeypatch.setattr(sys.modules[__name__], "failing", lambda config: seen.append(config) or 0)
    monkeypatch.setattr(cli, "_commands", lambda: {"group": {"only": cli.Command(_Config, f"{__name__}:failing", "")}})
    assert cli.main(["group", "only", "--value", "3"]) == 0
    assert seen == [_Config(value=3)]
