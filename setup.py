"""Ships the top-level `assets/` directory inside the package as `ttviz/_assets` (see ttviz/assets.py).

Everything else is declared in pyproject.toml; this file only adds the copy step to the wheel build.
"""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ASSETS = Path(__file__).resolve().parent / "assets"


class BuildPyWithAssets(build_py):
    def run(self) -> None:
        super().run()
        # Editable installs read assets/ from the checkout itself.
        if not getattr(self, "editable_mode", False):
            target = Path(self.build_lib) / "ttviz" / "_assets"
            shutil.rmtree(target, ignore_errors=True)
            shutil.copytree(ASSETS, target, ignore=shutil.ignore_patterns(".*"))


setup(cmdclass={"build_py": BuildPyWithAssets})
