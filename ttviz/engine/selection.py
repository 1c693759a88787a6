"""One step's library scoring for `choose`: exact TPS-RPM costs of the entries the policy's short list keeps.

With `Policy.shortlist` = None every entry is scored exactly (exhaustive, the paper's). Otherwise a coarse first
pass (`ttviz.registration.shortlist.coarse_costs`) ranks the candidates `choose` would consider (originals only,
the stage mask: filtered before shortlisting), `policies.shortlist` keeps the cheapest, and only those are scored
exactly, with the very function and padded library of the exhaustive call, so each kept entry's cost is bit for
bit its exhaustive cost. Entries left out cost +inf: `choose` then ranks the same groups (its n_candidates is
unchanged) and picks the exhaustive choice whenever the short list holds the entries that choice depends on.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ttviz.engine.policies import candidate_mask, shortlist
from ttviz.engine.presets import Policy
from ttviz.registration import SELECTION, RegistrationSettings, registration_costs
from ttviz.registration.shortlist import coarse_costs


def selection_costs(
    clouds: Sequence[np.ndarray],
    cloud: np.ndarray,
    *,
    policy: Policy,
    roots: np.ndarray,
    is_original: np.ndarray,
    allowed: np.ndarray | None = None,
    settings: RegistrationSettings = SELECTION,
    workers: int = 1,
) -> np.ndarray:
    """(L,) float64 costs of the library clouds (each (Nᵢ, 3)) against the (M, 3) test cloud: exact for every entry
    when policy.shortlist is None, else exact on the short list and +inf elsewhere. roots (L,) int, is_original
    (L,) bool, allowed (L,) bool or None: as `choose` takes them."""
    if policy.shortlist is None:
        return np.asarray(registration_costs(clouds, cloud, settings, workers=workers), dtype=np.float64)
    mask = candidate_mask(is_original, policy, allowed)
    candidates = np.flatnonzero(mask)
    cheap = np.full(len(clouds), np.inf)
    if len(candidates) > policy.shortlist:
        cheap[candidates] = coarse_costs([clouds[i] for i in candidates], cloud, workers=workers)
    kept = shortlist(cheap, roots=roots, mask=mask, policy=policy)
    costs = np.full(len(clouds), np.inf)
    costs[kept] = registration_costs(clouds, cloud, settings, workers=workers, entries=kept)
    return costs
