"""A regular (non-editable) install finds the shipped assets from anywhere; the lookup's error names the fix.

The wheel is built offline from a copy of the source (no build isolation: the test environment's setuptools),
installed without dependencies into a fresh virtual environment that borrows this environment's third-party
packages through a .pth file, and run from a directory outside the repository.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from ttviz import assets
from ttviz.errors import FileFormatError

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "setup.py", "MANIFEST.in", "README.md", "ttviz", "assets")


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", assets.ENV_VAR, "VIRTUAL_ENV")}
    env["PYTHONNOUSERSITE"] = "1"
    return env


def _venv_site_packages(venv: Path) -> Path:
    found = list((venv / "lib").glob("python*/site-packages"))
    assert len(found) == 1, found
    return found[0]


@pytest.mark.slow
def test_wheel_installed_outside_the_repository_finds_its_assets(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    for name in SOURCES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".*"))
        else:
            shutil.copy2(path, src / name)
    dist = tmp_path / "dist"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    subprocess.run(
        [*pip, "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index", "-w", str(dist), str(src)],
        check=True,
        env=_clean_env(),
        timeout=300,
    )
    (wheel,) = dist.glob("ttviz-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for shipped in ("gripper/gripper.xml", "demos/default/manifest.json", "tasks/eval.npz", "tasks/train_09.npz"):
        assert f"ttviz/_assets/{shipped}" in names

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    # Third-party packages come from this environment; .pth files inside it (an editable ttviz) are not processed.
    (_venv_site_packages(venv) / "borrowed.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    python = venv / "bin" / "python"
    subprocess.run(
        [*pip, "--python", str(python), "install", "-q", "--no-deps", "--no-index", str(wheel)],
        check=True,
        env=_clean_env(),
        timeout=300,
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    def run(program: Path, *args: str) -> str:
        """stdout of `program args` run from outside the repository, with no path to the source."""
        proc = subprocess.run(
            [str(program), *args], cwd=elsewhere, env=_clean_env(), capture_output=True, text=True, timeout=900
        )
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    where = run(python, "-c", "import ttviz.assets as a; print(a.assets_dir())")
    assert Path(where.strip()) == _venv_site_packages(venv).resolve() / "ttviz" / "_assets"
    # A worker process (spawn) builds the rope world from the installed gripper model.
    ttviz = venv / "bin" / "ttviz"
    report = json.loads(run(ttviz, "bench", "sim", "--drag-time", "0.05", "--repeats", "1", "--processes", "1"))
    assert report["bench"] == "sim" and report["parallel"]["processes"] == 1
    # The app loads the shipped library and tasks, serves, selects and plays a rollout, and exits.
    # (first fits compile the registration kernels: generous waits for a loaded machine, not a speed check)
    assert json.loads(run(ttviz, "bench", "app", "--port", "18731", "--timeout-s", "600"))["bench"] == "app"


def test_environment_variable_overrides_the_lookup(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "gripper").mkdir()
    (tmp_path / "gripper" / "gripper.xml").write_text("<mujoco/>")
    monkeypatch.setenv(assets.ENV_VAR, str(tmp_path))
    assert assets.gripper_xml() == tmp_path / "gripper" / "gripper.xml"
    assert assets.default_library() == tmp_path / "demos" / "default"


def test_a_wrong_environment_variable_names_itself_and_the_fix(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(assets.ENV_VAR, str(tmp_path))
    with pytest.raises(FileFormatError, match=rf"^{assets.ENV_VAR}=.*no gripper/gripper.xml there.*unset it$"):
        assets.assets_dir()


def test_missing_assets_error_is_one_line_naming_the_fix(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv(assets.ENV_VAR, raising=False)
    monkeypatch.setattr(assets, "_PACKAGE", tmp_path / "site-packages" / "ttviz")
    with pytest.raises(FileFormatError, match=rf"pip install \.`.*{assets.ENV_VAR}=<checkout>/assets") as info:
        assets.assets_dir()
    assert "\n" not in str(info.value)


def test_task_file_needs_exactly_one_match(tmp_path: Path) -> None:
    (tmp_path / "eval.npz").write_bytes(b"")
    assert assets.task_file(tmp_path, "eval") == tmp_path / "eval.npz"
    (tmp_path / "eval.json").write_text("{}")
    with pytest.raises(FileFormatError, match="exactly one task-set file named eval"):
        assets.task_file(tmp_path, "eval")


# ------------------------------------------------------------------------------------------------ layering
# docs/architecture.md's layers: each part (a top-level module or a subpackage of ttviz) and what it may import at
# run time, ttviz parts and third-party packages (the standard library always; None: any). Imports under
# `if TYPE_CHECKING:` are annotations only and not counted.
_BASE = {"errors", "geometry", "trajectory"}
_LOWER = _BASE | {"jsonfields", "atomic", "assets", "palette", "warp_grid", "knots", "registration", "rope_fit"}
_LOWER |= {"codec", "library", "sim", "tasks", "expert"}
LAYERS: dict[str, tuple[set[str], set[str] | None]] = {
    "errors": (set(), set()),
    "geometry": ({"errors"}, {"numpy", "scipy"}),
    "trajectory": ({"errors"}, {"numpy"}),
    "jsonfields": ({"errors"}, {"numpy"}),
    "atomic": ({"errors"}, set()),
    "assets": ({"errors"}, set()),
    "palette": (set(), set()),
    "warp_grid": (_BASE | {"palette"}, {"numpy"}),
    "knots": (_BASE, {"numpy", "scipy"}),
    "registration": (_BASE | {"knots"}, {"numpy", "scipy", "numba", "llvmlite", "threadpoolctl"}),
    "rope_fit": (_BASE, {"numpy"}),
    "codec": (_BASE | {"jsonfields"}, {"numpy"}),
    "library": (_BASE | {"jsonfields", "atomic", "codec"}, {"numpy"}),
    "sim": (_BASE | {"assets"}, {"numpy", "mujoco"}),
    "tasks": (_BASE | {"atomic", "library", "sim"}, {"numpy", "tqdm"}),
    "expert": (_BASE | {"knots", "library", "sim"}, {"numpy", "mujoco", "tqdm"}),
    "engine": (_LOWER, None),
    "scan": (_LOWER | {"engine"}, None),
    "app": (_LOWER | {"engine", "scan"}, None),
    "bench": (_LOWER | {"engine", "scan", "app"}, None),
    "demos_cli": (_LOWER, None),
    "cli": (_LOWER | {"engine", "scan", "app", "bench", "demos_cli"}, None),
    "__main__": ({"cli"}, set()),
}
# Third-party packages only these modules import (the math and the engine stay free of the viewers).
ONLY_IN = {"rerun": ("ttviz.engine.rerun_log", "ttviz.scan.recording"), "viser": ("ttviz.app.",)}


def _imports() -> dict[str, set[str]]:
    """Module name -> the absolute module names it imports at run time (any depth, TYPE_CHECKING blocks aside)."""
    import ast

    out: dict[str, set[str]] = {}
    package = Path(__file__).resolve().parents[1] / "ttviz"
    for path in sorted(package.rglob("*.py")):
        module = ".".join(path.relative_to(package.parent).with_suffix("").parts).removesuffix(".__init__")
        tree = ast.parse(path.read_text())
        typing_only = {
            id(n)
            for node in ast.walk(tree)
            if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING")
            for n in ast.walk(node)
        }
        names: set[str] = set()
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module == "ttviz":
                names |= {f"ttviz.{a.name}" for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module)
        out[module] = names
    return out


def _part(module: str) -> str:
    return module.split(".")[1]


def test_every_part_imports_only_what_the_architecture_doc_allows() -> None:
    problems = []
    for module, names in _imports().items():
        if module == "ttviz":
            continue
        part = _part(module)
        allowed_parts, allowed_packages = LAYERS[part]
        for name in sorted(names):
            top = name.split(".")[0]
            if top == "ttviz":
                if _part(name) != part and _part(name) not in allowed_parts:
                    problems.append(f"{module} imports {name}")
            elif top not in sys.stdlib_module_names:
                if allowed_packages is not None and top not in allowed_packages:
                    problems.append(f"{module} imports {top}")
                if top in ONLY_IN and not module.startswith(ONLY_IN[top]):
                    problems.append(f"{module} imports {top} (only {', '.join(ONLY_IN[top])} may)")
    assert not problems, problems


def test_the_parts_import_each_other_without_cycles() -> None:
    graph: dict[str, set[str]] = {}
    for module, names in _imports().items():
        if module != "ttviz":
            graph.setdefault(_part(module), set()).update(
                _part(n) for n in names if n.startswith("ttviz.") and _part(n) != _part(module)
            )
    done: set[str] = set()

    def visit(part: str, path: tuple[str, ...]) -> None:
        assert part not in path, f"import cycle: {' -> '.join((*path, part))}"
        if part not in done:
            for dep in sorted(graph.get(part, ())):
                visit(dep, (*path, part))
            done.add(part)

    for part in sorted(graph):
        visit(part, ())
    assert set(graph) == set(LAYERS), set(graph) ^ set(LAYERS)  # the table names every part, no more
