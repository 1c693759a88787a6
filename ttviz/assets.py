"""Where the shipped data lives: the gripper model, the demonstration library and the task sets.

The repository keeps them in `assets/` at its top level; the wheel build (setup.py) copies that directory into the
package as `ttviz/_assets`. One lookup, first match wins:

1. the directory named by the environment variable `TTVIZ_ASSETS`;
2. `ttviz/_assets` inside the installed package (a regular `pip install .`, or a wheel on a cluster node);
3. `assets/` beside the package in a source checkout (editable installs, `PYTHONPATH=<checkout>`).

Light on purpose (standard library only): command-line configs and worker processes import it.
"""

from __future__ import annotations

import os
from pathlib import Path

from ttviz.errors import FileFormatError

ENV_VAR = "TTVIZ_ASSETS"
_MARKER = Path("gripper") / "gripper.xml"
_PACKAGE = Path(__file__).resolve().parent


def assets_dir() -> Path:
    """The assets directory (see the module docstring for the lookup); a one-line error naming the fix otherwise."""
    env = os.environ.get(ENV_VAR)
    if env:
        root = Path(env).expanduser()
        if not (root / _MARKER).is_file():
            raise FileFormatError(f"{ENV_VAR}={env}: no {_MARKER} there; point it at an assets directory or unset it")
        return root
    for root in (_PACKAGE / "_assets", _PACKAGE.parent / "assets"):
        if (root / _MARKER).is_file():
            return root
    raise FileFormatError(
        f"ttviz's shipped assets are missing (no {_PACKAGE / '_assets'}, no source checkout); reinstall with "
        f"`pip install .` from a checkout, or set {ENV_VAR}=<checkout>/assets"
    )


def gripper_xml() -> Path:
    """The gripper model (MJCF)."""
    return assets_dir() / _MARKER


def default_library() -> Path:
    """The shipped demonstration library (36 original entries)."""
    return assets_dir() / "demos" / "default"


def default_tasks_dir() -> Path:
    """The directory of the shipped task sets (eval and train_00 … train_09)."""
    return assets_dir() / "tasks"


def task_file(tasks_dir: Path, name: str) -> Path:
    """The task-set file `name.*` in `tasks_dir` (exactly one)."""
    found = sorted(p for p in Path(tasks_dir).glob(f"{name}.*") if not p.name.startswith("."))
    if len(found) != 1:
        raise FileFormatError(f"{tasks_dir}: expected exactly one task-set file named {name}.*, found {len(found)}")
    return found[0]


def default_eval_tasks() -> Path:
    """The shipped evaluation task set."""
    return task_file(default_tasks_dir(), "eval")
