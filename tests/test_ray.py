"""Ray backend (issue 9): same results as the local pool, dead workers' units retried, clear missing-extra error.

Every Ray instance here is local (2 CPUs, no dashboard) and shut down when its test ends.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from ttviz import assets, cli
from ttviz.engine import runner
from ttviz.engine.presets import PRESETS
from ttviz.engine.ray_backend import RayBackend
from ttviz.engine.records import comparable
from ttviz.engine.work import execute_task
from ttviz.errors import InvalidInputError, MissingDependencyError

SMOKE = PRESETS["smoke"]


def _run(out: Path, **backend: Any) -> dict[str, Any]:
    return runner.run_experiment(
        SMOKE,
        out=out,
        workers=2,
        library_path=assets.default_library(),
        tasks_dir=assets.default_tasks_dir(),
        progress=False,
        **backend,
    )


def _results(out: Path) -> list[dict[str, Any]]:
    lines = (out / "results.jsonl").read_text().splitlines()
    return [comparable(json.loads(line)) for line in lines]


@pytest.fixture(scope="module")
def local_smoke(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("local") / "smoke"
    _run(out, backend="local")
    return out


@pytest.fixture(scope="module")
def ray_instance() -> Iterator[Any]:
    """One local Ray instance for this module's runs (a backend joins it and leaves it running)."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def _dies_once(marker: str) -> Any:
    """A unit executor whose first training unit kills its own worker process after one record, once."""

    def execute(task: Any) -> Iterator[Any]:
        for record in execute_task(task):
            yield record
            if task.task_id.startswith("train/") and not os.path.exists(marker):
                Path(marker).touch()
                os._exit(1)  # a dead worker, as if killed or out of memory

    return execute


def test_missing_ray_gives_install_hint(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: Any) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(MissingDependencyError, match=r"pip install 'ttviz\[ray\]'"):
        RayBackend(workers=1)
    out = tmp_path / "run"
    assert cli.main(["run", "--preset", "smoke", "--backend", "ray", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ttviz: error:") and "pip install 'ttviz[ray]'" in err
    assert len(err.splitlines()) == 1
    assert not out.exists()


def test_unreachable_cluster_is_a_user_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with pytest.raises(InvalidInputError, match=r"address: cannot join a Ray cluster at 'auto'.*ray start --head"):
        RayBackend(workers=1, address="auto")


@pytest.mark.slow
def test_ray_results_equal_local(local_smoke: Path, tmp_path: Path, ray_instance: Any) -> None:
    summary = _run(tmp_path / "ray", backend="ray")
    assert _results(tmp_path / "ray") == _results(local_smoke)
    assert len(_results(local_smoke)) == SMOKE.n_attempts()
    assert summary == json.loads((local_smoke / "summary.json").read_text())


@pytest.mark.slow
def test_dead_worker_unit_is_retried(
    local_smoke: Path, tmp_path: Path, ray_instance: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    marker = tmp_path / "died"
    monkeypatch.setattr(
        runner,
        "_make_backend",
        lambda kind, workers, address: RayBackend(workers=workers, execute=_dies_once(str(marker))),
    )
    _run(tmp_path / "ray", backend="ray")
    assert marker.exists()  # the training unit's worker died once, mid-unit; Ray re-ran the unit
    assert _results(tmp_path / "ray") == _results(local_smoke)


def _raises(log_dir: str) -> Any:
    """A unit executor that fails in the work itself, logging each start per unit."""

    def execute(task: Any) -> Iterator[Any]:
        with open(os.path.join(log_dir, task.task_id.replace("/", "_")), "a") as fh:
            fh.write("x")
        raise ValueError(f"bad unit {task.task_id}")
        yield

    return execute


@pytest.mark.slow
def test_errors_in_the_work_are_reported_not_retried(
    tmp_path: Path, ray_instance: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = tmp_path / "starts"
    log.mkdir()
    monkeypatch.setattr(
        runner, "_make_backend", lambda kind, workers, address: RayBackend(workers=workers, execute=_raises(str(log)))
    )
    with pytest.raises(RuntimeError, match=r"(?s)failed in a worker:\nRayTaskError\(ValueError\).*bad unit") as info:
        _run(tmp_path / "ray", backend="ray")
    assert "\x1b[" not in str(info.value)
    starts = [p.read_text() for p in log.iterdir()]
    assert starts and all(s == "x" for s in starts)  # started once each: an exception is not a lost worker
