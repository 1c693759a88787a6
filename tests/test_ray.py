"""Ray backend (issues 9, 33): same results as the local pool, units of killed or crashed workers retried by Ray,
a TtvizError not retried and its unit skipped, clear missing-extra error.

The runs join one two-node Ray cluster on this machine (`ray.cluster_utils.Cluster`: a head and a second node, 1 CPU
each, no dashboard), shut down when the module's tests end.
"""

from __future__ import annotations

import json
import os
import signal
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
from ttviz.errors import IncompleteRunError, InvalidInputError, MissingDependencyError, SimulationError

SMOKE = PRESETS["smoke"]


def _run(out: Path, **options: Any) -> dict[str, Any]:
    return runner.run_experiment(
        SMOKE,
        out=out,
        workers=2,
        library_path=assets.default_library(),
        tasks_dir=assets.default_tasks_dir(),
        progress=False,
        **options,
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
    """A two-node Ray cluster on this machine for this module's runs (a backend joins it and leaves it running)."""
    import ray
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        cluster.add_node(num_cpus=1)
        ray.init(address=cluster.address)
        cluster.wait_for_nodes()
        assert len(ray.nodes()) == 2
        yield ray
    finally:
        ray.shutdown()
        cluster.shutdown()


def _faults_once(marker_dir: str) -> Any:
    """A unit executor whose training unit's worker is killed (SIGKILL) after one record and whose first baseline
    chunk raises a ValueError (a crash of the work) before its attempt, each once."""

    def execute(task: Any) -> Iterator[Any]:
        crash = Path(marker_dir, "crashed")
        if task.task_id.startswith("eval/baseline/") and not crash.exists():
            crash.touch()
            raise ValueError("a crash in the work")
        for record in execute_task(task):
            yield record
            killed = Path(marker_dir, "killed")
            if task.task_id.startswith("train/") and not killed.exists():
                killed.touch()
                os.kill(os.getpid(), signal.SIGKILL)  # as the kernel's out-of-memory killer or a `kill -9` would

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
def test_killed_and_crashed_units_are_retried_by_ray(local_smoke: Path, tmp_path: Path, ray_instance: Any) -> None:
    _run(tmp_path / "ray", backend="ray", execute=_faults_once(str(tmp_path)))
    # The training unit's worker was killed mid-unit and a baseline chunk crashed; Ray re-ran both.
    assert (tmp_path / "killed").exists() and (tmp_path / "crashed").exists()
    assert _results(tmp_path / "ray") == _results(local_smoke)


def _raises(log_dir: str) -> Any:
    """A unit executor whose baseline chunks fail with a TtvizError, logging each start per unit."""

    def execute(task: Any) -> Iterator[Any]:
        if task.task_id.startswith("eval/baseline/"):
            with open(os.path.join(log_dir, task.task_id.replace("/", "_")), "a") as fh:
                fh.write("x")
            raise SimulationError(f"bad unit {task.task_id}")
        yield from execute_task(task)

    return execute


@pytest.mark.slow
def test_ttviz_errors_are_not_retried_and_their_units_skipped(
    local_smoke: Path, tmp_path: Path, ray_instance: Any, capsys: Any
) -> None:
    log = tmp_path / "starts"
    log.mkdir()
    with pytest.raises(IncompleteRunError) as info:
        _run(tmp_path / "ray", backend="ray", execute=_raises(str(log)))
    message = str(info.value)
    assert len(message.splitlines()) == 1 and "\x1b[" not in message
    assert "2 of 8 attempts not run, 2 work unit(s) skipped" in message
    assert "eval/baseline/e0000+1: SimulationError: bad unit eval/baseline/e0000+1" in message
    skipped = [line for line in capsys.readouterr().err.splitlines() if line.startswith("ttviz: skipped")]
    assert len(skipped) == 2 and "eval/baseline/e0001+1 (1 attempts not run): SimulationError" in skipped[1]
    starts = [p.read_text() for p in log.iterdir()]
    assert len(starts) == 2 and all(s == "x" for s in starts)  # started once each: a TtvizError is not retried
    # Everything else ran (a re-run resumes the rest: test_faults.py), and the summary counts what is missing.
    assert json.loads((tmp_path / "ray" / "summary.json").read_text())["n_missing"] == 2
    assert _results(tmp_path / "ray") == [r for r in _results(local_smoke) if not r["key"].startswith("eval/baseline")]
