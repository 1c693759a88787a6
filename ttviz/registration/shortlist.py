"""The cheap first pass of library selection: TPS-RPM on small subsamples, whose cost ranks entries as the exact one.

Selection scores every library entry against the test cloud with `SELECTION` (10 annealing iterations on the full
clouds, ≈ 135 points each); its time grows with the library. The first pass runs the same batched registration
(`registration_costs`: compiled kernels, entries one by one, the same settings) on farthest-point subsamples of
`COARSE_POINTS` points of both clouds, ≈ 5 times cheaper per entry; the exact scoring then runs on the entries it
ranks cheapest (`ttviz.engine.selection`). Why this pass (docs/method.md §11): the cost is a bending energy after
an almost free affine part, which a descriptor distance does not see (a chamfer distance between unit-box clouds
put the exact argmin about 60th of 210 on average). Resolution matters more than the schedule: on held-out training
clouds 48 points ranked the exact argmin better than 24, 32 or 64. It still misses now and then (once 284th of
300), which is why the short list is not the default.

Everything is deterministic: the subsample starts at the point farthest from the centroid and adds the point
farthest from those taken (ties: lowest index), and keeps the cloud's order. The compiled path and its float64
numpy reference are those of `registration_costs` (`precision`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.geometry import check_points
from ttviz.registration.batch import PreparedLibrary, prepare_library, registration_costs
from ttviz.registration.settings import SELECTION, RegistrationSettings

COARSE_POINTS = 48
COARSE: RegistrationSettings = SELECTION


def subsample(cloud: np.ndarray, points: int) -> np.ndarray:
    """(min(N, points), 3) farthest-point subsample of the (N, 3) cloud, in the cloud's order (points >= 4: a TPS
    fit in 3-D needs them)."""
    if isinstance(points, bool) or not isinstance(points, int | np.integer) or points < 4:
        raise InvalidInputError(f"points: expected an integer >= 4, got {points!r}")
    cloud = check_points("cloud", cloud, min_points=1)
    if len(cloud) <= points:
        return cloud
    return _subsample(cloud.tobytes(), len(cloud), points)


@functools.lru_cache(maxsize=16384)
def _subsample(data: bytes, n: int, points: int) -> np.ndarray:
    """Cached by content: a library's entries come back every step."""
    cloud = np.frombuffer(data, dtype=np.float64).reshape(n, 3)
    taken = np.zeros(n, dtype=bool)
    i = int(np.argmax(np.sum((cloud - cloud.mean(axis=0)) ** 2, axis=1)))
    nearest = np.full(n, np.inf)
    for _ in range(points):
        taken[i] = True
        nearest = np.minimum(nearest, np.sum((cloud - cloud[i]) ** 2, axis=1))
        i = int(np.argmax(nearest))
    out = cloud[taken]
    out.flags.writeable = False
    return out


def prepare_coarse(
    library_clouds: Sequence[np.ndarray],
    *,
    points: int = COARSE_POINTS,
    settings: RegistrationSettings = COARSE,
    workers: int = 1,
) -> PreparedLibrary:
    """The `points`-point subsamples of the library clouds (each (Nᵢ, 3)), prepared for `coarse_costs`."""
    return prepare_library([subsample(c, points) for c in library_clouds], settings=settings, workers=workers)


def coarse_costs(
    library: PreparedLibrary,
    test_cloud: np.ndarray,
    *,
    entries: np.ndarray | None = None,
    points: int = COARSE_POINTS,
    settings: RegistrationSettings = COARSE,
    workers: int = 1,
) -> np.ndarray:
    """(L,) first-pass cost of every entry of a `prepare_coarse` library (or (K,) of `entries`) against the (M, 3)
    test cloud: `settings`' registration cost between their `points`-point subsamples (the library's prepared with
    the same `points` and settings). Lower ranks closer to the exact cost's argmin; the values are not comparable
    with exact costs."""
    return registration_costs(library, subsample(test_cloud, points), settings, workers=workers, entries=entries)
