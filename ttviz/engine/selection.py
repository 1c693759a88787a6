"""One step's library scoring for `choose`: exact TPS-RPM costs of the entries the policy's short list keeps.

With `Policy.shortlist` = None every entry is scored exactly (exhaustive, the paper's; `transfer.selection_costs`,
pooled over the observation's voxel grids under `cost_grids`). Otherwise a coarse first pass
(`ttviz.registration.shortlist.coarse_costs`, on the test cloud alone) ranks the candidates `choose` would
consider (originals only, the stage mask: filtered before shortlisting), `policies.shortlist` keeps the cheapest,
and only those are scored exactly, by the same function on the same padded library as the exhaustive call, so each
kept entry's cost is bit for bit its exhaustive cost. Entries left out cost +inf: `choose` then counts the same
candidates and picks the exhaustive choice whenever the short list holds the entries that choice depends on.
Under `Policy.cost_weights` "both" the exact costs weigh both clouds' cells by their counts; the first pass does not.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ttviz.engine.policies import candidate_mask, shortlist
from ttviz.engine.presets import Policy
from ttviz.engine.transfer import selection_costs
from ttviz.errors import InvalidInputError
from ttviz.library import Library
from ttviz.registration import SELECTION, PreparedLibrary, RegistrationSettings, prepare_library
from ttviz.registration.shortlist import coarse_costs, prepare_coarse


@dataclass(frozen=True, eq=False)
class SelectionLibrary:
    """A library's clouds prepared once for every step of an attempt (held here, so that the process-wide caches
    cannot evict one library while the other is in use). exact: the selection settings' operators, None where they
    have none (weighted fits); coarse: the first pass's, None when the policy scores every entry; cell_counts: the
    entries' (Nᵢ,) cell counts where the policy's cost weighs them (cost_weights "both"), else None."""

    clouds: tuple[np.ndarray, ...]
    exact: PreparedLibrary | None
    coarse: PreparedLibrary | None
    cell_counts: tuple[np.ndarray, ...] | None

    def __len__(self) -> int:
        return len(self.clouds)


def cost_counts(library: Library, policy: Policy) -> list[np.ndarray] | None:
    """Every entry's (Nᵢ,) `cell_counts` in entry order where the policy's selection cost weighs them (cost_weights
    "both"; an InvalidInputError naming the first entry without), else None."""
    if policy.cost_weights == "uniform":
        return None
    for e in library.entries:
        if e.cell_counts is None:
            raise InvalidInputError(
                f'cost_weights: "both" needs every library entry\'s cell counts; entry {e.id!r} keeps none '
                "(`ttviz demos counts` adds the originals')"
            )
    return [e.cell_counts for e in library.entries]


def prepare_selection(
    clouds: Sequence[np.ndarray],
    *,
    policy: Policy,
    settings: RegistrationSettings = SELECTION,
    workers: int = 1,
    cell_counts: Sequence[np.ndarray] | None = None,
) -> SelectionLibrary:
    """The library clouds (each (Nᵢ, 3)) prepared for `step_costs` under `policy` and `settings`. cell_counts: each
    cloud's (Nᵢ,) cell counts (`cost_counts`), which the policy's cost_weights "both" needs."""
    if policy.cost_weights == "both" and cell_counts is None:
        raise InvalidInputError('cell_counts: cost_weights "both" needs the library clouds\' cell counts')
    exact = None if settings.weighted_fit else prepare_library(clouds, settings=settings, workers=workers)
    coarse = None if policy.shortlist is None else prepare_coarse(clouds, workers=workers)
    counts = tuple(cell_counts) if policy.cost_weights == "both" else None
    return SelectionLibrary(tuple(clouds), exact, coarse, counts)


def step_costs(
    library: SelectionLibrary,
    observed: Sequence[np.ndarray],
    *,
    policy: Policy,
    roots: np.ndarray,
    is_original: np.ndarray,
    allowed: np.ndarray | None = None,
    settings: RegistrationSettings = SELECTION,
    workers: int = 1,
    counts: np.ndarray | None = None,
    entries: np.ndarray | None = None,
) -> np.ndarray:
    """(L,) float64 selection costs of the library's entries against an observation (`observed`: its clouds on the
    voxel grids, the (M, 3) test cloud first, as `transfer.selection_costs` takes them): exact for every entry when
    policy.shortlist is None, else exact on the short list and +inf elsewhere. roots (L,) int, is_original (L,)
    bool, allowed (L,) bool or None: as `choose` takes them. counts: the test cloud's (M,) cell counts, which
    cost_weights "both" needs. library: `prepare_selection` with the same policy and settings. entries (K,) int:
    only those entries' (K,) exact costs, bit for bit their costs in the full call (exhaustive scoring only)."""
    source = library.clouds if library.exact is None else library.exact
    exact = {"cost_grids": policy.cost_grids, "settings": settings, "workers": workers}
    if policy.cost_weights == "both":
        if counts is None:
            raise InvalidInputError('counts: cost_weights "both" needs the observed cloud\'s cell counts')
        if library.cell_counts is None:
            raise InvalidInputError('library: prepared without cell counts, the policy\'s cost_weights is "both"')
        exact |= {"x_mass": library.cell_counts, "y_mass": counts}
    if policy.shortlist is None:
        return selection_costs(source, observed, entries=entries, **exact)
    if entries is not None:
        raise InvalidInputError("entries: a policy with a short list scores the entries it keeps, not given ones")
    if library.coarse is None:
        raise InvalidInputError("library: prepared for exhaustive scoring, the policy has a short list")
    mask = candidate_mask(is_original, policy, allowed)
    candidates = np.flatnonzero(mask)
    cheap = np.full(len(library), np.inf)
    if len(candidates) > policy.shortlist:
        cheap[candidates] = coarse_costs(library.coarse, observed[0], entries=candidates, workers=workers)
    kept = shortlist(cheap, roots=roots, mask=mask, policy=policy)
    costs = np.full(len(library), np.inf)
    costs[kept] = selection_costs(source, observed, entries=kept, **exact)
    return costs
