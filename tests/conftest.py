"""Shared test configuration.

Browser tests skip on a developer machine without Chromium, but under CI (CI=true) such a skip fails the run.
"""

from __future__ import annotations

import os

import pytest

from ttviz.errors import InvalidInputError

os.environ.setdefault("MUJOCO_GL", "egl")


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and _in_ci() and item.get_closest_marker("browser") is not None:
        report.outcome = "failed"
        report.longrepr = f"browser test skipped under CI=true (not allowed): {report.longrepr}"


class ObserveOnly:
    """A rope world whose execution is refused, so an attempt stops after selection and transfer."""

    def __init__(self, world: object) -> None:
        self._world = world

    def __getattr__(self, name: str) -> object:
        return getattr(self._world, name)

    def execute(self, trajectory: object, **_: object) -> object:
        raise InvalidInputError("execution skipped by the test")
