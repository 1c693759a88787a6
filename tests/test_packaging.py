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
            [str(program), *args], cwd=elsewhere, env=_clean_env(), capture_output=True, text=True, timeout=300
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
    assert json.loads(run(ttviz, "bench", "app", "--port", "18731"))["bench"] == "app"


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
