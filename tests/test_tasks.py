"""Initial-state distribution (SPEC §6) and task-set files."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.geometry import polyline_length
from ttviz.sim.config import RopeConfig
from ttviz.tasks import (
    PerturbationSettings,
    TaskSet,
    load_tasks,
    perturb_rope,
    save_tasks,
    tasks_bytes,
    xy_self_intersects,
)


def _straight(n: int = 51, length: float = 1.0) -> np.ndarray:
    x = np.linspace(-length / 2, length / 2, n)
    return np.stack([x, 0.1 * np.ones(n), np.full(n, 0.008)], axis=1)


def _u_shape(n: int = 51) -> np.ndarray:
    """A 1 m rope bent into a narrow U (strands 12 cm apart): perturbations often cross it."""
    t = np.linspace(0.0, 1.0, n)
    arm, r = 0.5 - np.pi * 0.06 / 2, 0.06
    s = t * (2 * arm + np.pi * r)
    pts = []
    for si in s:
        if si < arm:
            pts.append([si, -r])
        elif si < arm + np.pi * r:
            a = (si - arm) / r - np.pi / 2
            pts.append([arm + r * np.cos(a), r * np.sin(a)])
        else:
            pts.append([arm - (si - arm - np.pi * r), r])
    pts = np.array(pts)
    return np.column_stack([pts, np.full(n, 0.008)])


def test_self_intersection_detector() -> None:
    assert not xy_self_intersects(_straight())
    assert not xy_self_intersects(_u_shape())
    cross = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0.5, -1, 0.3]], dtype=float)  # last segment passes over
    assert xy_self_intersects(cross)
    folded = np.array([[0, 0, 0], [1, 0, 0], [1, 1e-3, 0], [0.5, 0, 0]], dtype=float)  # ends on the first segment
    assert xy_self_intersects(folded)
    hairpin = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [1.5, 0, 0]], dtype=float)  # doubles straight back
    assert xy_self_intersects(hairpin)
    overlap = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0.5, 1, 0], [0.5, 0, 0], [0.2, 0, 0]], dtype=float)
    assert xy_self_intersects(overlap)  # the last segment lies along the first


@pytest.mark.parametrize("shape", [_straight, _u_shape])
def test_perturbation_properties(shape) -> None:
    nodes = shape()
    rng = np.random.default_rng(7)
    L0 = polyline_length(nodes)
    thetas = []
    for _ in range(200):
        p = perturb_rope(nodes, rng)
        assert p.nodes.shape == nodes.shape
        assert abs(polyline_length(p.nodes) - L0) / L0 < 0.02
        assert not xy_self_intersects(p.nodes)
        np.testing.assert_allclose(p.nodes[:, 2], nodes[:, 2])
        thetas.append(p.theta)
        # the rope really moved: mean displacement of the order of the 10 cm control displacements
        assert 0.01 < np.linalg.norm(p.nodes - nodes, axis=1).mean() < 0.5
    thetas = np.array(thetas)
    assert thetas.min() >= 0.0 and thetas.max() <= np.pi / 4
    assert thetas.max() - thetas.min() > 0.6  # spread over the range
    both = [perturb_rope(nodes, rng, settings=PerturbationSettings(rotation="both_ways")).theta for _ in range(100)]
    assert min(both) < 0 < max(both) and max(np.abs(both)) <= np.pi / 4


def test_perturbation_deterministic() -> None:
    a = perturb_rope(_u_shape(), np.random.default_rng(3))
    b = perturb_rope(_u_shape(), np.random.default_rng(3))
    np.testing.assert_array_equal(a.nodes, b.nodes)
    assert a.theta == b.theta


def test_zero_displacement_is_pure_rotation_about_median() -> None:
    nodes = _u_shape()
    p = perturb_rope(nodes, np.random.default_rng(0), settings=PerturbationSettings(displacement=0.0))
    med = np.median(nodes, axis=0)
    c, s = np.cos(p.theta), np.sin(p.theta)
    expect = nodes.copy()
    expect[:, :2] = (nodes[:, :2] - med[:2]) @ np.array([[c, -s], [s, c]]).T + med[:2]
    np.testing.assert_allclose(p.nodes, expect, atol=1e-12)


def test_rejection_redraws_from_the_unperturbed_rope() -> None:
    """A rejected draw leaves no trace: the result equals a fresh perturbation using the last draw's angles."""
    nodes = _u_shape()
    settings = PerturbationSettings(displacement=0.15)
    rng = np.random.default_rng(11)
    for _ in range(100):
        state = rng.bit_generator.state
        p = perturb_rope(nodes, rng, settings=settings)
        if p.draws > 1:
            break
    else:
        pytest.fail("expected some draw to be rejected for a narrow U")
    replay = np.random.default_rng()
    replay.bit_generator.state = state
    replay.uniform(size=7 * (p.draws - 1))  # skip the rejected draws' angles
    skip_rejects = perturb_rope(nodes, replay, settings=settings)
    assert skip_rejects.draws == 1
    np.testing.assert_array_equal(skip_rejects.nodes, p.nodes)


def test_perturbation_rejects_bad_input() -> None:
    with pytest.raises(InvalidInputError, match="nodes"):
        perturb_rope(np.zeros((5, 2)), np.random.default_rng(0))


def _taskset(n: int = 4) -> TaskSet:
    rng = np.random.default_rng(0)
    return TaskSet(
        initial_nodes=rng.normal(size=(n, 51, 3)),
        seeds=rng.integers(0, 2**63, n).astype(np.uint64),
        source_demo=rng.integers(0, 36, n),
        theta=rng.uniform(0, np.pi / 4, n),
        draws=np.ones(n, dtype=np.int64),
        meta={"command": "ttviz tasks generate --n 4"},
    )


def test_taskset_round_trip_bytes_deterministic(tmp_path: Path) -> None:
    ts = _taskset()
    save_tasks(ts, tmp_path / "a.npz")
    save_tasks(_taskset(), tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes() == tasks_bytes(ts)
    back = load_tasks(tmp_path / "a.npz")
    for name in ("initial_nodes", "seeds", "source_demo", "theta", "draws"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ts, name))
    assert back.meta["command"] == ts.meta["command"] and back.meta["format"] == "ttviz-tasks"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "b.npz"]


def _rewrite(src: Path, dst: Path, replace: dict[str, bytes | None]) -> None:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for name in zin.namelist():
            data = replace.get(name, zin.read(name))
            if data is not None:
                zout.writestr(name, data)


def test_corrupt_task_files_rejected(tmp_path: Path) -> None:
    good = tmp_path / "good.npz"
    save_tasks(_taskset(), good)
    with pytest.raises(FileFormatError, match="cannot read"):
        load_tasks(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"hello")
    with pytest.raises(FileFormatError, match="not a zip"):
        load_tasks(tmp_path / "junk.npz")
    _rewrite(good, tmp_path / "m.npz", {"theta.npy": None})
    with pytest.raises(FileFormatError, match=r"missing member 'theta\.npy'"):
        load_tasks(tmp_path / "m.npz")
    _rewrite(good, tmp_path / "v.npz", {"meta.json": b'{"format": "ttviz-tasks", "version": 7}'})
    with pytest.raises(FileFormatError, match="field 'version'"):
        load_tasks(tmp_path / "v.npz")
    buf = io.BytesIO()
    np.save(buf, np.full((4, 51, 3), np.nan))
    _rewrite(good, tmp_path / "n.npz", {"initial_nodes.npy": buf.getvalue()})
    with pytest.raises(FileFormatError, match="initial_nodes: contains NaN"):
        load_tasks(tmp_path / "n.npz")
    buf = io.BytesIO()
    np.save(buf, np.zeros(3))
    _rewrite(good, tmp_path / "s.npz", {"theta.npy": buf.getvalue()})
    with pytest.raises(FileFormatError, match=r"theta: expected shape \(4,\)"):
        load_tasks(tmp_path / "s.npz")


# --- generation in the simulator --------------------------------------------------------------------------------

ASSETS = Path(__file__).resolve().parents[1] / "assets"


def _tiny_library():
    from ttviz.library import Demonstration, Library, LibraryEntry
    from ttviz.trajectory import GripperTrajectory, Trajectory

    g = GripperTrajectory(np.eye(4)[None], np.ones(1))
    entries, demos = [], []
    n = RopeConfig().n_vertices  # demonstrations are recorded with the world's vertex count
    for k, nodes in enumerate([_straight(n), _u_shape(n) - [0.2, 0.0, 0.0]]):
        eid = f"d{k}.step0"
        entries.append(LibraryEntry(eid, 0, None, eid, nodes, nodes, Trajectory(g, g)))
        demos.append(Demonstration(f"d{k}", nodes, (eid,)))
    return Library(tuple(entries), tuple(demos))


def _check_states(ts: TaskSet) -> None:
    from ttviz.sim import RopeWorld

    world = RopeWorld()
    for nodes in ts.initial_nodes:
        world.laid_vertices(nodes)  # an attempt's reset accepts it (raises otherwise)
        assert abs(polyline_length(nodes) - 1.0) < 0.02
        assert not xy_self_intersects(nodes)
        assert np.all(np.abs(nodes[:, :2]) < np.array(world.config.table_size) / 2)  # on the table
        assert np.all(nodes[:, 2] > 0.0) and np.all(nodes[:, 2] < 0.05)  # lying on the table
    assert np.all((ts.theta >= 0) & (ts.theta <= np.pi / 4))


@pytest.mark.slow
def test_generate_tasks_deterministic_and_independent_of_workers() -> None:
    from ttviz.tasks import generate_tasks

    lib = _tiny_library()
    one = generate_tasks(lib, 4, np.random.default_rng(5), workers=1, command="test")
    two = generate_tasks(lib, 4, np.random.default_rng(5), workers=2, command="test")
    assert tasks_bytes(one) == tasks_bytes(two)
    first = generate_tasks(lib, 2, np.random.default_rng(5), workers=1, command="test")
    np.testing.assert_array_equal(first.initial_nodes, one.initial_nodes[:2])  # task i depends on i only
    assert one.initial_nodes.shape == (4, RopeConfig().n_vertices, 3) and set(one.source_demo) <= {0, 1}
    assert len(set(one.seeds.tolist())) == 4
    _check_states(one)
    # the perturbation really moves the rope away from its demonstration
    for nodes, d in zip(one.initial_nodes, one.source_demo, strict=True):
        assert np.linalg.norm(nodes - lib.demos[d].initial_nodes, axis=1).mean() > 0.01
    with pytest.raises(InvalidInputError, match="n"):
        generate_tasks(lib, 0, np.random.default_rng(0))


SHIPPED_TASKS = {"eval": (300, 1000)} | {f"train_{k:02d}": (170, k) for k in range(10)}


def test_shipped_task_sets_load_with_their_commands() -> None:
    seeds = set()
    for name, (n, seed) in SHIPPED_TASKS.items():
        ts = load_tasks(ASSETS / "tasks" / f"{name}.npz")
        assert len(ts) == n
        assert ts.meta["command"] == (
            f"ttviz tasks generate --library assets/demos/default --n {n} --seed {seed} --out assets/tasks/{name}.npz"
        )
        _check_states(ts)
        seeds.add(seed)
        assert ts.source_demo.min() >= 0 and ts.source_demo.max() < 36
    assert len(seeds) == len(SHIPPED_TASKS)


@pytest.mark.slow
def test_shipped_eval_set_regenerates() -> None:
    """Spot check: the first 3 states of the shipped eval set regenerate bit for bit from its command."""
    from ttviz.library import load_library
    from ttviz.tasks import generate_tasks

    ts = load_tasks(ASSETS / "tasks" / "eval.npz")
    lib = load_library(ASSETS / "demos" / "default")
    again = generate_tasks(lib, 3, np.random.default_rng(1000), workers=1)
    for name in ("initial_nodes", "seeds", "source_demo", "theta", "draws"):
        np.testing.assert_array_equal(getattr(again, name), getattr(ts, name)[:3])
    assert again.meta["library_initial_nodes_sha256"] == ts.meta["library_initial_nodes_sha256"]
