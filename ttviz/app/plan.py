"""Pure view planning: from a selection and what is cached, what the registration view shows and which jobs
it still needs. No threads, no viser, no computation: tested directly (tests/test_app_plan.py).

Each warp panel is drawn from the best fit available: the execution fit when it is cached, else the preview fit
(the 10-iteration schedule) while the execution fit is computed; the known-correspondence warp has only the
execution fit (it is cheap). The bootstrapped panel warps from a derived entry of the selected entry's root: the
one chosen in the GUI, the selected entry itself when it is derived, the nearest one by selection cost, or, when
the root has none, a state made in simulation halfway to the test scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Union

from ttviz.app import compute, scene
from ttviz.app.scene import WarpMethod
from ttviz.app.state import CostsJob, HalfwayJob, JobCaches, JobFailure, JobKey, MadeState, SceneJob, Selection, ViewJob
from ttviz.errors import InvalidInputError

if TYPE_CHECKING:
    from ttviz.app.compute import Quality, WarpView
    from ttviz.app.scenes import TestScene
    from ttviz.library import Library, LibraryEntry

Panel = Union["WarpView", JobFailure, None]  # a fit to draw, why there is none, or not known yet


@dataclass(frozen=True)
class RegistrationPlan:
    """test: the scene (None until simulated); panels: one per warp method drawn; jobs: what to start, in order;
    wanted: the view fits this selection draws (a queued fit not in it is dropped when it would start)."""

    test: TestScene | None
    panels: tuple[Panel, ...]
    jobs: tuple[JobKey, ...]
    wanted: frozenset[ViewJob]


def methods(sel: Selection) -> tuple[WarpMethod, ...]:
    """The warp methods drawn: Fig. 4's three and the rope-aware one side by side, else the selected one."""
    return scene.SIDE_BY_SIDE if sel.side_by_side else (sel.method,)


def selected_entry(sel: Selection, library: Library) -> LibraryEntry:
    """The selected library entry."""
    if sel.entry_id is None:
        raise InvalidInputError("selection: no library entry is selected")
    return library.get(sel.entry_id)


def derived_for(sel: Selection, library: Library, caches: JobCaches) -> LibraryEntry | None:
    """The bootstrapped method's derived entry, or None while unknown (costs or the made state pending)."""
    entry = selected_entry(sel, library)
    candidates = library.derived_of(entry.root)
    if not candidates:
        made = caches.made.get(HalfwayJob(entry.root, sel.scene_key))
        return made.entry if made is not None else None
    if sel.derived_id is not None:
        return library.get(sel.derived_id)
    if not entry.is_original:
        return entry
    costs = caches.costs.get(CostsJob(sel.scene_key))
    if costs is None:
        return None
    return min(candidates, key=lambda e: costs[e.id])


def plan_registration(sel: Selection, library: Library, caches: JobCaches) -> RegistrationPlan:
    """What the registration view of `sel` draws now and which jobs it needs (see the module docstring)."""
    key = sel.scene_key
    entry = selected_entry(sel, library)
    test = caches.scenes.get(SceneJob(key))
    if test is None:
        return RegistrationPlan(None, (), (SceneJob(key),), frozenset())
    jobs: list[JobKey] = [] if CostsJob(key) in caches.costs else [CostsJob(key)]
    panels: list[Panel] = []
    wanted: set[ViewJob] = set()
    for method in methods(sel):
        derived_id: str | None = None
        if method == "bootstrapped":
            derived = derived_for(sel, library, caches)
            if derived is None:
                halfway = HalfwayJob(entry.root, key)
                if library.derived_of(entry.root):
                    panels.append(None)  # the nearest one is known once the selection costs are in
                elif (failure := caches.made.failure(halfway)) is not None:
                    panels.append(JobFailure(f"no derived entry with root {entry.root}: {failure.reason}"))
                else:
                    jobs.append(halfway)
                    panels.append(None)
                continue
            derived_id = derived.id
        best: Panel = None
        qualities: tuple[Quality, ...] = ("execution", "preview") if compute.previewed(method) else ("execution",)
        for quality in qualities:
            vkey = ViewJob(entry.id, key, method, derived_id, quality)
            wanted.add(vkey)
            if best is None:
                best = caches.views.result(vkey)
                if best is None:
                    jobs.append(vkey)
        panels.append(best)
    return RegistrationPlan(test, tuple(panels), tuple(jobs), frozenset(wanted))


def view_library(derived_id: str | None, library: Library, made: list[MadeState]) -> Library:
    """The library a view fit uses: the app's, or one extended with the made state it warps from."""
    for state in made:
        if state.entry.id == derived_id:
            return state.library
    return library
