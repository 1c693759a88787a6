"""The app's view planning without a browser, a server or any fit: what is drawn and which jobs start."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from ttviz.app.jobcache import JobCache
from ttviz.app.plan import derived_for, plan_registration
from ttviz.app.state import CostsJob, HalfwayJob, JobCaches, JobFailure, MadeState, SceneJob, Selection, ViewJob
from ttviz.errors import InvalidInputError
from ttviz.library import Library, LibraryEntry
from ttviz.trajectory import GripperTrajectory, Trajectory

SCENE = ("task", 0)


def _entry(id_: str, parent: str | None = None, root: str | None = None) -> LibraryEntry:
    pts = np.random.default_rng(len(id_)).normal(size=(6, 3))
    poses = np.repeat(np.eye(4)[None], 2, axis=0)
    traj = Trajectory(GripperTrajectory(poses, np.ones(2)), GripperTrajectory(poses, np.ones(2)))
    return LibraryEntry(id_, 0, parent, root or id_, pts, pts, traj)


LIB = Library((_entry("a"), _entry("b"), _entry("a+1", "a", "a"), _entry("a+2", "a", "a")))
TEST = SimpleNamespace(label="task 0", cloud=np.zeros((6, 3)))


def _caches(
    *,
    scenes: dict | None = None,
    costs: dict | None = None,
    views: dict | None = None,
    made: dict | None = None,
    failed: dict | None = None,
) -> JobCaches:
    """The job caches holding these results (scenes and costs by scene key, the rest by job key)."""
    c = JobCaches()
    for key, test in ({SCENE: TEST} if scenes is None else scenes).items():
        c.scenes.put(SceneJob(key), test)
    for key, value in (costs or {}).items():
        c.costs.put(CostsJob(key), value)
    for cache, results in ((c.views, views), (c.made, made)):
        for key, value in (results or {}).items():
            cache.put(key, value)
    for key, failure in (failed or {}).items():
        c.of(key).fail(key, failure)
    return c


def test_a_job_cache_holds_a_value_a_pending_key_or_a_failure() -> None:
    cache: JobCache[str, int] = JobCache()
    assert cache.claim("a") and not cache.claim("a") and cache.busy and cache.result("a") is None
    cache.put("a", 1)
    assert cache.result("a") == 1 and not cache.busy and not cache.claim("a")
    assert cache.claim("b")
    cache.fail("b", JobFailure("singular"))
    assert cache.result("b") == JobFailure("singular") and not cache.claim("b")  # not started again
    snapshot = cache.copy()
    cache.put("c", 3)
    assert "c" not in snapshot and "c" in cache


def _view(quality: str) -> SimpleNamespace:
    return SimpleNamespace(quality=quality)


def test_a_missing_scene_is_simulated_first_and_nothing_is_drawn() -> None:
    planned = plan_registration(Selection("a", SCENE), LIB, _caches(scenes={}))
    assert planned.test is None and planned.panels == () and planned.jobs == (SceneJob(SCENE),)


def test_nothing_cached_asks_for_costs_and_both_fits() -> None:
    planned = plan_registration(Selection("a", SCENE), LIB, _caches())
    execution, preview = (ViewJob("a", SCENE, "tps_rpm", None, q) for q in ("execution", "preview"))
    assert planned.test is TEST and planned.panels == (None,)
    assert planned.jobs == (CostsJob(SCENE), execution, preview)
    assert planned.wanted == {execution, preview}


def test_the_preview_is_drawn_until_the_execution_fit_lands() -> None:
    execution, preview = (ViewJob("a", SCENE, "tps_rpm", None, q) for q in ("execution", "preview"))
    early = _view("preview")
    planned = plan_registration(Selection("a", SCENE), LIB, _caches(costs={SCENE: {}}, views={preview: early}))
    assert planned.panels == (early,) and planned.jobs == (execution,)
    final = _view("execution")
    planned = plan_registration(
        Selection("a", SCENE), LIB, _caches(costs={SCENE: {}}, views={preview: early, execution: final})
    )
    assert planned.panels == (final,) and planned.jobs == ()


def test_known_correspondences_have_no_preview_and_failures_are_shown() -> None:
    known = ViewJob("a", SCENE, "known", None, "execution")
    planned = plan_registration(Selection("a", SCENE, method="known"), LIB, _caches(costs={SCENE: {}}))
    assert planned.jobs == (known,) and planned.wanted == {known}
    planned = plan_registration(
        Selection("a", SCENE, method="known"), LIB, _caches(costs={SCENE: {}}, failed={known: JobFailure("singular")})
    )
    assert planned.panels == (JobFailure("singular"),) and planned.jobs == ()


def test_bootstrapped_warps_from_the_nearest_derived_entry_once_costs_are_known() -> None:
    sel = Selection("a", SCENE, method="bootstrapped")
    assert derived_for(sel, LIB, _caches()) is None
    planned = plan_registration(sel, LIB, _caches())
    assert planned.panels == (None,) and planned.jobs == (CostsJob(SCENE),)
    costs = {"a": 1.0, "b": 2.0, "a+1": 0.5, "a+2": 0.2}
    planned = plan_registration(sel, LIB, _caches(costs={SCENE: costs}))
    assert planned.jobs == tuple(ViewJob("a", SCENE, "bootstrapped", "a+2", q) for q in ("execution", "preview"))
    # A chosen derived entry wins over the nearest; a selected derived entry is its own bootstrap source.
    assert derived_for(replace(sel, derived_id="a+1"), LIB, _caches(costs={SCENE: costs})).id == "a+1"
    assert derived_for(replace(sel, entry_id="a+1"), LIB, _caches()).id == "a+1"


def test_a_root_without_derived_entries_gets_a_state_made_halfway() -> None:
    sel = Selection("b", SCENE, side_by_side=True)
    halfway = HalfwayJob("b", SCENE)
    planned = plan_registration(sel, LIB, _caches(costs={SCENE: {}}))
    assert len(planned.panels) == 4 and halfway in planned.jobs  # (b)-(d) of Fig. 4 and (e) the rope-aware warp
    assert {k.method for k in planned.wanted} == {"tps_rpm", "known", "rope"}
    assert {k.quality for k in planned.wanted if k.method == "rope"} == {"execution"}  # one fit: no preview
    made = _entry("b+halfway", "b", "b")
    planned = plan_registration(
        sel, LIB, _caches(costs={SCENE: {}}, made={halfway: MadeState(made, LIB.with_entries([made]))})
    )
    assert ViewJob("b", SCENE, "bootstrapped", "b+halfway", "execution") in planned.jobs
    planned = plan_registration(sel, LIB, _caches(costs={SCENE: {}}, failed={halfway: JobFailure("rope fell off")}))
    assert planned.panels[2] == JobFailure("no derived entry with root b: rope fell off")
    assert halfway not in planned.jobs


def test_no_selected_entry_is_refused() -> None:
    with pytest.raises(InvalidInputError, match="no library entry is selected"):
        plan_registration(Selection(None, SCENE), LIB, _caches())


def test_warp_controls_act_only_on_what_is_shown() -> None:
    from ttviz.app.gui import warp_controls

    sel = Selection(entry_id="a")
    plain = warp_controls(sel, derived_choices=True)
    assert plain.method and plain.side_by_side and plain.threshold
    assert not plain.derived  # TPS-RPM alone: no bootstrapped warp to take a derived entry for
    # The weight threshold filters correspondence lines: without them it has nothing to act on.
    assert not warp_controls(replace(sel, show_corr=False), derived_choices=True).threshold
    # The bootstrap entry acts on panel (d) side by side and on the bootstrapped warp (drawn or executed) ...
    assert warp_controls(replace(sel, side_by_side=True), derived_choices=True).derived
    assert warp_controls(replace(sel, method="bootstrapped", view="rollout"), derived_choices=True).derived
    assert not warp_controls(replace(sel, side_by_side=True, view="rollout"), derived_choices=True).derived
    # ... when the entry has a derived entry to choose.
    assert not warp_controls(replace(sel, side_by_side=True), derived_choices=False).derived
    # The failure step view shows the attempt's own warp of its step, alone: method and Fig. 4 cannot act there.
    step = warp_controls(replace(sel, view="step", method="bootstrapped", side_by_side=True), derived_choices=True)
    assert not (step.method or step.side_by_side or step.derived) and step.threshold
