"""Batched library scoring: `registration_costs` = `tps_rpm_bij(entry, test).cost` for every entry at once.

With unit fit weights (`weighted_fit=False`, as `SELECTION`), a TPS fit on a fixed cloud is a linear map of the
targets. One generalised eigendecomposition per cloud, K̃ V = (ΦᵀΦ + R̃) V diag(σ) with Vᵀ(ΦᵀΦ + R̃)V = I, gives
the fit for every λ as z' = diag(1/(1+λσ)) (UᵀY + h) with U = ΦV, h = VᵀR̃z₀: the fitted values are U z', the
bending energy is Σₖ σₖ‖z'ₖ‖². So each iteration is a few batched matmuls. Entries are padded to a common size
(padded points sit far away, so their correspondences are exactly 0) and processed in chunks that stay in cache,
all iterations of a chunk at once.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from types import ModuleType

import numpy as np
import scipy.linalg

from ttviz.errors import InvalidInputError
from ttviz.geometry import check_points
from ttviz.registration.fast import LANES, kernels, single_threaded_blas
from ttviz.registration.rpm import CORR_FLOOR, augment, check_mass, check_workers, pairwise_distance, tps_rpm_bij
from ttviz.registration.settings import SELECTION, RegistrationSettings
from ttviz.registration.tps import TpsBasis, UnitBox

# Where padded points sit (unit-box coordinates): exp(-distance / (2 r)) underflows to exactly 0.
_FAR = 1e4
# Entries per chunk: a chunk's (c, N+1, M+1) arrays stay (mostly) in the CPU cache through all iterations.
_CHUNK = 8
# Byte budgets of the per-cloud operators (about N·(N+4)·8 bytes each: 180 kB at N = 150) and of the stacked
# libraries (about L·N·(N+4)·8 bytes each) kept; `set_cache_bytes` changes them.
_CLOUD_CACHE_BYTES = 128 * 2**20
_LIBRARY_CACHE_BYTES = 128 * 2**20


@dataclass(frozen=True, eq=False)
class PreparedCloud:
    """One cloud's unit-weight fit operator (unit-box coordinates). u (N,Z), sigma (Z,), h (Z,3), lin (3,Z)."""

    box: UnitBox
    points: np.ndarray  # (N,3) scaled
    u: np.ndarray
    sigma: np.ndarray
    h: np.ndarray
    lin: np.ndarray  # rows 1..3 of V: the linear part B = lin @ z


def prepare_cloud(cloud: np.ndarray, rho: np.ndarray, *, name: str = "cloud") -> PreparedCloud:
    """The unit-weight TPS fit operator of a (N,3) cloud for rotation penalty rho (3,)."""
    box = UnitBox.of(cloud, name=name)
    xs = box.apply(cloud)
    basis = TpsBasis(xs, name=name)
    basis.check_determined(rho, name=name)
    gram = basis.gram.copy()
    idx = np.arange(1, 4)
    gram[idx, idx] += rho
    try:
        sigma, v = scipy.linalg.eigh(basis.bend, gram, driver="gvd", check_finite=False)
    except np.linalg.LinAlgError:
        raise InvalidInputError(f"{name}: the TPS fit is singular (nearly duplicate points?)") from None
    sigma = np.maximum(sigma, 0.0)  # K̃ is PSD; clip round-off below 0
    prep = PreparedCloud(box=box, points=xs, u=basis.phi @ v, sigma=sigma, h=v[1:4].T * rho, lin=v[1:4].copy())
    for arr in (prep.points, prep.u, prep.sigma, prep.h, prep.lin):
        arr.flags.writeable = False  # shared through the cache
    return prep


def _nbytes(obj: object) -> int:
    """Bytes held by the arrays and byte strings in a cache key or value."""
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, bytes):
        return len(obj)
    if isinstance(obj, tuple):
        return sum(_nbytes(o) for o in obj)
    return sum(_nbytes(v) for v in vars(obj).values()) if hasattr(obj, "__dict__") else 0


class _LRU:
    """A least-recently-used map holding at most `max_bytes` of keys and values (but always the newest item),
    safe to share between threads."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self.data: OrderedDict[object, tuple[object, int]] = OrderedDict()
        self.bytes = 0
        self.lock = threading.Lock()

    def get(self, key: object) -> object | None:
        with self.lock:
            item = self.data.get(key)
            if item is None:
                return None
            self.data.move_to_end(key)
            return item[0]

    def put(self, key: object, value: object) -> None:
        with self.lock:
            if key in self.data:
                self.bytes -= self.data.pop(key)[1]
            size = _nbytes(key) + _nbytes(value)
            self.data[key] = (value, size)
            self.bytes += size
            self._evict()

    def resize(self, max_bytes: int) -> None:
        with self.lock:
            self.max_bytes = max_bytes
            self._evict()

    def _evict(self) -> None:
        while self.bytes > self.max_bytes and len(self.data) > 1:
            self.bytes -= self.data.popitem(last=False)[1][1]


_CLOUD_CACHE = _LRU(_CLOUD_CACHE_BYTES)
_LIBRARY_CACHE = _LRU(_LIBRARY_CACHE_BYTES)


def set_cache_bytes(*, clouds: int, libraries: int) -> None:
    """Byte budgets of this process's caches of prepared cloud operators and stacked libraries (LRU eviction)."""
    for name, value in (("clouds", clouds), ("libraries", libraries)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise InvalidInputError(f"{name}: expected a byte count >= 0, got {value!r}")
    _CLOUD_CACHE.resize(clouds)
    _LIBRARY_CACHE.resize(libraries)


def clear_caches() -> None:
    """Forget every prepared cloud and library (for cold-start measurements)."""
    for cache in (_CLOUD_CACHE, _LIBRARY_CACHE):
        with cache.lock:
            cache.data.clear()


def _cloud_key(cloud: np.ndarray, rho: np.ndarray) -> tuple[object, ...]:
    return (cloud.shape, cloud.tobytes(), rho.tobytes())


def _cached_cloud(cloud: np.ndarray, rho: np.ndarray, name: str) -> PreparedCloud:
    key = _cloud_key(cloud, rho)
    prep = _CLOUD_CACHE.get(key)
    if prep is None:
        prep = prepare_cloud(cloud, rho, name=name)
        _CLOUD_CACHE.put(key, prep)
    return prep  # type: ignore[return-value]


@dataclass(frozen=True, eq=False)
class PreparedLibrary:
    """Padded per-entry fit operators of L library clouds (keep it and pass it to `registration_costs`).

    points (L,N,3) scaled (padded rows far away), u (L,N,Z), sigma (L,Z), h (L,Z,3), lin (L,3,Z), sizes (L,),
    zsizes (L,) basis columns, medians (L,3), sums (L,3) of the real scaled points.
    """

    rho: np.ndarray
    points: np.ndarray
    u: np.ndarray
    sigma: np.ndarray
    h: np.ndarray
    lin: np.ndarray
    sizes: np.ndarray
    zsizes: np.ndarray
    medians: np.ndarray
    sums: np.ndarray

    def __post_init__(self) -> None:
        for value in vars(self).values():
            value.flags.writeable = False  # shared through the cache

    def __len__(self) -> int:
        return len(self.sizes)


def _padded_columns(u: np.ndarray) -> np.ndarray:
    """(..., Z) u with its last axis zero-padded to a multiple of the compiled kernels' `LANES`."""
    z = u.shape[-1]
    out = np.zeros((*u.shape[:-1], -(-z // LANES) * LANES))
    out[..., :z] = u
    return out


def prepare_library(
    library_clouds: Sequence[np.ndarray], *, settings: RegistrationSettings = SELECTION, workers: int = 1
) -> PreparedLibrary:
    """PreparedLibrary of library clouds (each (Nᵢ,3)); per-cloud operators are cached by content and prepared by
    `workers` threads (LAPACK releases the GIL)."""
    _check_settings(settings)
    rho = settings.rot_coefs()
    clouds = _check_clouds(library_clouds)
    key = (rho.tobytes(), *(_cloud_key(c, rho)[:2] for c in clouds))
    lib = _LIBRARY_CACHE.get(key)
    if lib is not None:
        return lib
    check_workers(workers)
    jobs = [(c, f"library_clouds[{i}]") for i, c in enumerate(clouds)]
    if workers == 1:
        preps = [_cached_cloud(c, rho, name) for c, name in jobs]
    else:
        with ThreadPoolExecutor(workers) as pool:
            preps = list(pool.map(lambda job: _cached_cloud(job[0], rho, job[1]), jobs))
    count, n_max = len(preps), max(len(p.points) for p in preps)
    z_max = -(-max(p.u.shape[1] for p in preps) // LANES) * LANES  # whole vectors for the compiled kernels
    points = np.full((count, n_max, 3), _FAR)
    u = np.zeros((count, n_max, z_max))
    sigma = np.zeros((count, z_max))
    h = np.zeros((count, z_max, 3))
    lin = np.zeros((count, 3, z_max))
    for i, p in enumerate(preps):
        n, z = p.u.shape
        points[i, :n] = p.points
        u[i, :n, :z] = p.u
        sigma[i, :z] = p.sigma
        h[i, :z] = p.h
        lin[i, :, :z] = p.lin
    lib = PreparedLibrary(
        rho=rho,
        points=points,
        u=u,
        sigma=sigma,
        h=h,
        lin=lin,
        sizes=np.array([len(p.points) for p in preps]),
        zsizes=np.array([p.u.shape[1] for p in preps]),
        medians=np.array([np.median(p.points, axis=0) for p in preps]),
        sums=np.array([p.points.sum(axis=0) for p in preps]),
    )
    _LIBRARY_CACHE.put(key, lib)
    return lib


def _check_clouds(library_clouds: Sequence[np.ndarray]) -> list[np.ndarray]:
    clouds = [check_points(f"library_clouds[{i}]", c, min_points=2) for i, c in enumerate(library_clouds)]
    if not clouds:
        raise InvalidInputError("library_clouds: expected at least one cloud, got none")
    return clouds


def _check_settings(settings: object) -> None:
    if not isinstance(settings, RegistrationSettings):
        raise InvalidInputError(f"settings: expected a RegistrationSettings, got {type(settings).__name__}")


def registration_costs(
    library_clouds: Sequence[np.ndarray] | PreparedLibrary,
    test_cloud: np.ndarray,
    settings: RegistrationSettings = SELECTION,
    *,
    workers: int = 1,
    entries: np.ndarray | None = None,
    x_mass: Sequence[np.ndarray] | None = None,
    y_mass: np.ndarray | None = None,
) -> np.ndarray:
    """(L,) `tps_rpm_bij(library_clouds[i], test_cloud, settings=settings, x_mass=x_mass[i], y_mass=y_mass).cost`
    for every entry, batched.

    library_clouds: (Nᵢ,3) clouds or a `PreparedLibrary` (keep one to skip even the cache look-up). workers: threads
    sharing the entries (compiled kernels and numpy release the GIL; each entry is computed alone, so results do not
    depend on it). `settings.precision` picks the compiled float32 path (default) or the float64 numpy one. Settings
    with `weighted_fit=True` have no fixed fit operator; they run `tps_rpm_bij` per entry.
    entries (K,) int: score only these entries and return their (K,) costs, bit for bit those of the full call (the
    whole library is prepared and padded as for it; a short list of the selection scores this way).
    x_mass: L arrays, entry i's (Nᵢ,) point masses, and y_mass (M,): the test cloud's (`tps_rpm_bij`'s masses:
    finite, > 0, each scaled to mean 1; None: unit masses, bit for bit the unweighted costs).
    """
    _check_settings(settings)
    check_workers(workers)
    count = len(library_clouds)
    picked = np.arange(count) if entries is None else _check_entries(entries, count)
    test = check_points("test_cloud", test_cloud, min_points=2)
    y_mass = check_mass("y_mass", y_mass, len(test), cloud="test_cloud")
    if x_mass is not None and len(x_mass) != count:
        raise InvalidInputError(f"x_mass: expected one mass array per library cloud ({count}), got {len(x_mass)}")
    if settings.weighted_fit:
        if isinstance(library_clouds, PreparedLibrary):
            raise InvalidInputError("library_clouds: a PreparedLibrary needs settings with weighted_fit=False")
        clouds = _check_clouds(library_clouds)
        x_masses = [None] * count if x_mass is None else x_mass
        return np.array(
            [tps_rpm_bij(clouds[i], test, settings=settings, x_mass=x_masses[i], y_mass=y_mass).cost for i in picked]
        )
    if isinstance(library_clouds, PreparedLibrary):
        lib = library_clouds
        if not np.array_equal(lib.rho, settings.rot_coefs()):
            raise InvalidInputError("library_clouds: PreparedLibrary was prepared with a different settings.rot_coef")
    else:
        lib = prepare_library(library_clouds, settings=settings, workers=workers)
    masses = _padded_masses(lib, x_mass), np.ones(len(test)) if y_mass is None else y_mass
    compiled = kernels() if settings.precision == "float32" else None
    if compiled is not None:
        with single_threaded_blas():
            return _score_compiled(compiled, lib, test, settings, workers, picked, masses)
    prep = prepare_cloud(test, lib.rho, name="test_cloud")
    chunks = [picked[start : start + _CHUNK] for start in range(0, len(picked), _CHUNK)]
    if workers == 1 or len(chunks) == 1:
        return np.concatenate([_score_chunk(lib, sl, prep, settings, masses) for sl in chunks])
    with ThreadPoolExecutor(min(workers, len(chunks))) as pool:
        return np.concatenate(list(pool.map(lambda sl: _score_chunk(lib, sl, prep, settings, masses), chunks)))


def _padded_masses(lib: PreparedLibrary, x_mass: Sequence[np.ndarray] | None) -> np.ndarray:
    """(L, N) float64 row masses of the library's points, each entry's checked and scaled to mean 1 (ones without
    x_mass), 0 on the padded rows. Checked and scaled all at once: this runs at every selection step."""
    real = np.arange(lib.points.shape[1]) < lib.sizes[:, None]
    if x_mass is None:
        return real.astype(np.float64)
    try:
        flat = np.concatenate([np.asarray(m, dtype=np.float64) for m in x_mass])
    except (TypeError, ValueError):
        flat = None
    shaped = all(np.shape(m) == (n,) for m, n in zip(x_mass, lib.sizes, strict=True))
    if flat is None or not shaped or not (np.all(np.isfinite(flat)) and np.all(flat > 0)):
        for i, n in enumerate(lib.sizes):  # raises, naming the first bad entry
            check_mass(f"x_mass[{i}]", x_mass[i], n, cloud=f"library cloud {i}")
    starts = np.concatenate([[0], np.cumsum(lib.sizes)[:-1]])
    out = np.zeros(real.shape)
    out[real] = flat / np.repeat(np.add.reduceat(flat, starts) / lib.sizes, lib.sizes)
    return out


def _check_entries(entries: object, count: int) -> np.ndarray:
    """(K,) int64 indices into a library of `count` entries."""
    arr = np.asarray(entries)
    if arr.ndim != 1 or arr.dtype.kind not in "iu" or len(arr) == 0 or arr.min() < 0 or arr.max() >= count:
        raise InvalidInputError(f"entries: expected a non-empty (K,) int array of indices below {count}")
    return arr.astype(np.int64)


def _score_compiled(
    compiled: ModuleType,
    lib: PreparedLibrary,
    test_cloud: np.ndarray,
    settings: RegistrationSettings,
    workers: int,
    picked: np.ndarray,
    masses: tuple[np.ndarray, np.ndarray],
) -> np.ndarray:
    """`registration_costs` of the entries `picked` (K,) by the compiled float32 kernels, split between `workers`
    threads (masses: `_padded_masses` (L, N) and the test cloud's (M,)).

    The first iteration's correspondences need no fit operator of the test cloud, so with workers >= 2 one thread
    runs them for every entry, part by part, while another prepares that operator (an eigendecomposition, ≈ 10 % of
    the scoring at 150 entries); each part's scoring starts once both are ready. Every entry is computed alone and in
    the same order of operations, so the costs do not depend on `workers`.
    """
    box = UnitBox.of(test_cloud, name="test_cloud")
    ys = box.apply(test_cloud)
    out = np.full(len(lib), np.nan)
    x_targets, y_targets = np.empty(lib.points.shape), np.empty((len(lib), len(ys), 3))
    rads, iters = settings.radius_schedule(), settings.sinkhorn_iters
    prior, frac = settings.outlier_prior, settings.outlier_frac
    lib_args = (lib.points, lib.sizes, lib.medians, ys, np.median(ys, axis=0), rads, prior, frac, iters, CORR_FLOOR)
    x_masses, y_mass = masses

    def first(part: np.ndarray) -> None:
        compiled.first_correspondences(part, *lib_args, x_masses, y_mass, x_targets, y_targets)

    def score(part: np.ndarray, test: PreparedCloud) -> None:
        compiled.score_entries(
            part, lib.points, lib.sizes, lib.zsizes, lib.u, lib.sigma, lib.h, lib.lin, x_targets, y_targets,
            ys, _padded_columns(test.u), test.sigma, test.h, test.lin,
            lib.rho, settings.bend_schedule(), rads, prior, frac, iters, CORR_FLOOR, x_masses, y_mass,
            settings.cost == "objective", out,
        )  # fmt: skip

    parts = np.array_split(picked, min(workers, len(picked)))
    if len(parts) == 1:
        test = prepare_cloud(test_cloud, lib.rho, name="test_cloud")
        first(parts[0])
        score(parts[0], test)
        return out[picked]
    ready = [threading.Event() for _ in parts]

    def first_parts() -> None:
        try:
            for part, event in zip(parts, ready, strict=True):
                first(part)
                event.set()
        finally:
            for event in ready:  # wake every waiter; a failure is raised below
                event.set()

    with ThreadPoolExecutor(len(parts)) as pool:
        firsts = pool.submit(first_parts)
        operator = pool.submit(prepare_cloud, test_cloud, lib.rho, name="test_cloud")

        def score_part(i: int) -> None:
            ready[i].wait()
            if not firsts.done() or firsts.exception() is None:
                score(parts[i], operator.result())

        scored = [pool.submit(score_part, i) for i in range(len(parts))]
        firsts.result()
        for job in scored:
            job.result()
    return out[picked]


def _score_chunk(
    lib: PreparedLibrary,
    sl: np.ndarray,
    test: PreparedCloud,
    settings: RegistrationSettings,
    masses: tuple[np.ndarray, np.ndarray],
) -> np.ndarray:
    """Costs of the library entries `sl` (indices) against the prepared test cloud: all iterations, batched
    (masses: `_padded_masses` (L, N) and the test cloud's (M,))."""
    x, u, sigma, h = lib.points[sl], lib.u[sl], lib.sigma[sl], lib.h[sl]
    sizes = lib.sizes[sl]
    c, n, _ = x.shape
    y = test.points
    m = len(y)
    real = np.arange(n)[None, :] < sizes[:, None]  # (c, N)
    far = np.where(real, 0.0, _FAR)[..., None]  # (c, N, 1)
    prior, frac = settings.outlier_prior, settings.outlier_frac
    # Balanced matrix with outlier row N and column M; padded rows hold only a 1 in the outlier column, and have
    # zero row mass (a) and zero initial scaling (r), so they stay exactly 0 and never divide by 0.
    prob = np.zeros((c, n + 1, m + 1))
    prob[:, :n, m] = np.where(real, prior, 1.0)
    prob[:, n, :m] = prior
    prob[:, n, m] = prior * np.sqrt(sizes * m)
    x_masses, y_mass = masses
    a = np.concatenate([x_masses[sl, :n], np.full((c, 1), m * frac)], axis=1)  # (c, N+1)
    b = np.ones((c, m + 1))
    b[:, :m] = y_mass
    b[:, m] = sizes * frac
    r0 = (a > 0).astype(np.float64)
    inner = prob[:, :n, :m]
    inner_t = np.swapaxes(inner, 1, 2)
    u_t = np.swapaxes(u, 1, 2)
    ug_t = test.u.T
    sum_y = y.sum(axis=0)
    sum_x = lib.sums[sl][:, None, :]
    shift = (np.median(y, axis=0) - lib.medians[sl])[:, None, :]
    x_warped = x + shift
    y_warped = y[None] - shift
    rho = lib.rho
    x_left, y_right = augment(x, side="left"), augment(y, side="right")
    dist, dist_inv = np.empty((c, n, m)), np.empty((c, n, m))
    for lam, rad in zip(settings.bend_schedule(), settings.radius_schedule(), strict=True):
        pairwise_distance(augment(x_warped, side="left"), y_right, out=dist)
        dist += pairwise_distance(x_left, augment(y_warped, side="right"), out=dist_inv)
        dist *= -0.5 / rad
        np.exp(dist, out=inner)
        r = r0
        for _ in range(settings.sinkhorn_iters):
            col = b / (r[:, None, :] @ prob)[:, 0, :]
            r = a / (prob @ col[:, :, None])[:, :, 0]
        rn, cm = r[:, :n, None], col[:, :m, None]
        fwd = inner @ np.concatenate([cm * y[None], cm], axis=2)  # (c, N, 4): P (c∘y), P c
        bwd = inner_t @ np.concatenate([rn * x, rn], axis=2)  # (c, M, 4): Pᵀ (r∘x), Pᵀ r
        x_target = (rn * fwd[..., :3] + CORR_FLOOR * sum_y) / (rn * fwd[..., 3:] + CORR_FLOOR * m)
        y_target = (cm * bwd[..., :3] + CORR_FLOOR * sum_x) / (cm * bwd[..., 3:] + CORR_FLOOR * sizes[:, None, None])
        z_f = (u_t @ x_target + h) / (1.0 + lam * sigma)[..., None]
        z_g = (ug_t @ y_target + test.h) / (1.0 + lam * test.sigma)[:, None]
        x_warped = u @ z_f + far
        y_warped = test.u @ z_g
    bend_f = np.einsum("lz,lzd->l", sigma, z_f * z_f)
    bend_g = np.einsum("z,lzd->l", test.sigma, z_g * z_g)
    if settings.cost == "bending":
        return bend_f + bend_g
    eye = np.eye(3)
    res_f = np.sum(np.where(real[..., None], x_warped - x_target, 0.0) ** 2, axis=(1, 2))
    res_g = np.sum((y_warped - y_target) ** 2, axis=(1, 2))
    rot_f = np.sum(rho[:, None] * (lib.lin[sl] @ z_f - eye) ** 2, axis=(1, 2))
    rot_g = np.sum(rho[:, None] * (test.lin @ z_g - eye) ** 2, axis=(1, 2))
    return res_f + res_g + lam * (bend_f + bend_g) + rot_f + rot_g
