"""The one registration-and-transfer API: one method per `Policy.registration`, the engine's transfer built on it,
and `ttviz transfer` running the policy's registration."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from typing import get_args, get_type_hints

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from ttviz import cli
from ttviz.assets import default_eval_tasks, default_library
from ttviz.engine.presets import Policy
from ttviz.engine.registrations import NAMES, method_named, methods
from ttviz.engine.transfer import fit_composed, pad_empty_rows, transfer
from ttviz.errors import InvalidInputError
from ttviz.library import Library, load_library, save_library
from ttviz.registration import (
    EXECUTION,
    fit_from_correspondence,
    known_registration,
    order_from_nodes,
    rope_registration,
    tps_rpm_bij,
)
from ttviz.scan.clouds import save_cloud
from ttviz.scan.pipeline import transfer_to_cloud
from ttviz.scan.trajectory_file import load_trajectory_file
from ttviz.sim import RopeWorld
from ttviz.tasks import load_tasks


@pytest.fixture(scope="module")
def scene() -> tuple[Library, np.ndarray, np.ndarray]:
    """(the first two demonstrations' entries, a task rope's observed cloud, its nodes)."""
    library = load_library(default_library())
    small = Library(library.entries[:6], library.demos[:2], library.meta)
    world = RopeWorld()
    world.reset(load_tasks(default_eval_tasks()).initial_nodes[5])
    world.move_grippers_away()
    cloud, nodes = world.observe(np.random.default_rng(4)), world.rope_nodes()
    world.close()
    return small, cloud, nodes


def test_every_policy_registration_has_one_method() -> None:
    assert tuple(methods()) == NAMES == get_args(get_type_hints(Policy)["registration"])
    assert all(method_named(name).name == name for name in NAMES)
    for unknown in (lambda: method_named("icp"), lambda: Policy(registration="icp")):
        with pytest.raises(InvalidInputError, match=r"registration: expected one of \('tps_rpm', 'rope', 'known'\)"):
            unknown()


def test_naming_a_registration_imports_no_method() -> None:
    # Policy and the CLI's configs name a method; its module (scipy) waits for the first `methods()` call.
    code = "import sys, ttviz.engine.presets, ttviz.scan.command; print('scipy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "False"


def test_the_methods_are_the_registrations_they_name(scene) -> None:
    library, cloud, nodes = scene
    entry = library.entries[0]
    with threadpool_limits(limits=1, user_api="blas"):  # as transfer() runs
        direct = {
            "tps_rpm": tps_rpm_bij(entry.cloud, cloud, settings=EXECUTION),
            "rope": rope_registration(
                entry.cloud, cloud, settings=EXECUTION, x_order=order_from_nodes(entry.cloud, entry.nodes)
            ),
            "known": known_registration(entry.cloud, entry.nodes, cloud, nodes, settings=EXECUTION),
        }
    for name, want in direct.items():
        got = transfer(library, entry, cloud, mode="iterated", registration=name, test_nodes=nodes)
        probe = entry.trajectory.left.positions
        assert np.array_equal(got.warp.transform(probe), want.f.transform(probe)), name
        assert got.reg_cost == float(want.cost) and np.array_equal(got.registration.corr, want.corr), name
    with pytest.raises(InvalidInputError, match='"known": needs the test rope\'s nodes'):
        transfer(library, entry, cloud, mode="iterated", registration="known")


def test_cell_counts_reach_the_tps_rpm_registration_and_the_others_reject_them(scene) -> None:
    library, cloud, nodes = scene
    rng = np.random.default_rng(6)
    counts = rng.integers(1, 40, len(cloud))
    entry = dataclasses.replace(library.entries[0], cell_counts=rng.integers(1, 40, len(library.entries[0].cloud)))
    library = Library((entry, *library.entries[1:]), library.demos, library.meta)
    with threadpool_limits(limits=1, user_api="blas"):  # as transfer() runs
        want = {
            "samples": tps_rpm_bij(entry.cloud, cloud, settings=EXECUTION, y_mass=counts),
            "both": tps_rpm_bij(entry.cloud, cloud, settings=EXECUTION, x_mass=entry.cell_counts, y_mass=counts),
        }
    for weights, reg in want.items():
        for mode in ("iterated", "warp_root"):  # warp_root from an original: the entry's own registration
            got = transfer(library, entry, cloud, mode=mode, cell_weights=weights, test_counts=counts)
            assert np.array_equal(got.registration.corr, reg.corr) and got.reg_cost == float(reg.cost), (weights, mode)
    assert not np.array_equal(want["samples"].corr, want["both"].corr)
    plain = transfer(library, entry, cloud, mode="iterated", test_counts=counts)  # uniform: the counts unused
    assert not np.array_equal(plain.registration.corr, want["samples"].corr)
    assert np.array_equal(plain.registration.corr, transfer(library, entry, cloud, mode="iterated").registration.corr)
    for name in ("rope", "known"):
        with pytest.raises(InvalidInputError, match=f'^y_mass: registration "{name}" does not weigh the test'):
            transfer(
                library, entry, cloud, mode="iterated", registration=name, test_nodes=nodes, cell_weights="samples",
                test_counts=counts,
            )  # fmt: skip
    with pytest.raises(InvalidInputError, match=r'^cell_weights: "samples" weighs test_cloud\'s cells'):
        transfer(
            library, entry, cloud, mode="iterated", cell_weights="samples", test_counts=counts, grid_clouds=(cloud,)
        )
    with pytest.raises(
        InvalidInputError, match=r'^test_counts: cell_weights "both" needs the test cloud\'s cell counts'
    ):
        transfer(library, entry, cloud, mode="iterated", cell_weights="both")
    other = dataclasses.replace(library.entries[1], cell_counts=None)  # an entry from a library without counts
    with pytest.raises(
        InvalidInputError, match=rf"^cell_weights: \"both\" needs every library entry's cell counts; entry '{other.id}'"
    ):
        transfer(library, other, cloud, mode="iterated", cell_weights="both", test_counts=counts)


def test_warp_root_pads_the_rows_every_registration_called_outliers(scene) -> None:
    library, cloud, _ = scene
    root = library.entries[0]
    corr = tps_rpm_bij(root.cloud, cloud, settings=EXECUTION).corr.copy()
    corr[:3] = 0.0  # three root points matched nothing
    padded = pad_empty_rows(corr)
    assert np.all(padded[:3] == 1e-12 / corr.shape[1]) and np.array_equal(padded[3:], corr[3:])
    assert np.all(corr[:3] == 0.0)  # the argument is left alone
    warp = fit_composed(root.cloud, cloud, corr, settings=EXECUTION)
    want = fit_from_correspondence(
        root.cloud, cloud, padded, bend_coef=EXECUTION.bend_final, rot_coef=EXECUTION.rot_coef
    )
    assert np.array_equal(warp.transform(root.cloud), want.transform(root.cloud))


def test_a_scan_transfer_runs_the_policys_registration(scene) -> None:
    library, cloud, _ = scene
    result = transfer_to_cloud(
        library, cloud, Policy(registration="rope", cell_weights="uniform", cost_weights="uniform")
    )
    chosen = library.get(result.chosen)
    with threadpool_limits(limits=1, user_api="blas"):  # as the scan transfer (and every attempt) runs
        want = transfer(library, chosen, cloud, mode="iterated", registration="rope")
        plain = transfer(library, chosen, cloud, mode="iterated")
    assert np.array_equal(result.transfer.trajectory.left.T_world_tool, want.trajectory.left.T_world_tool)
    assert not np.allclose(plain.trajectory.left.T_world_tool, want.trajectory.left.T_world_tool, atol=1e-4)
    with pytest.raises(InvalidInputError, match="only a simulated rope has"):
        transfer_to_cloud(library, cloud, Policy(registration="known", cell_weights="uniform", cost_weights="uniform"))


def test_the_transfer_command_takes_the_registration(scene, tmp_path, capsys) -> None:
    library, cloud, _ = scene
    save_library(library, tmp_path / "lib")
    save_cloud(tmp_path / "scan.npy", cloud)
    args = ["transfer", "--cloud", str(tmp_path / "scan.npy"), "--library", str(tmp_path / "lib")]
    assert cli.main([*args, "--registration", "rope", "--out", str(tmp_path / "t.json")]) == 0
    doc = load_trajectory_file(tmp_path / "t.json")
    assert doc.settings["policy"]["registration"] == "rope"
    assert cli.main([*args, "--registration", "known"]) == 2
    assert 'registration "known": needs the test rope\'s nodes' in capsys.readouterr().err
