"""Warps as a protocol, their composition (iterated TPS) and pose transfer through a warp (SPEC §4)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.geometry import check_points, nearest_rotation


@runtime_checkable
class Warp(Protocol):
    """Anything mapping (M,3) points to (M,3) with a (M,3,3) Jacobian J[i, a, b] = ∂f_a/∂x_b."""

    def transform(self, points: np.ndarray) -> np.ndarray: ...

    def jacobian(self, points: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class ComposedWarp:
    """x -> second(first(x)); Jacobian by the chain rule."""

    first: Warp
    second: Warp

    def transform(self, points: np.ndarray) -> np.ndarray:
        return self.second.transform(self.first.transform(points))

    def jacobian(self, points: np.ndarray) -> np.ndarray:
        pts = check_points("points", points)
        return self.second.jacobian(self.first.transform(pts)) @ self.first.jacobian(pts)


@dataclass(frozen=True)
class AveragedWarp:
    """x -> mean_k warps[k](x); its Jacobian is the mean of theirs (the exact derivative of the mean)."""

    warps: tuple[Warp, ...]

    def __post_init__(self) -> None:
        if not self.warps:
            raise InvalidInputError("warps: expected at least one warp to average")
        for k, w in enumerate(self.warps):
            _check_warp(f"warps[{k}]", w)

    def transform(self, points: np.ndarray) -> np.ndarray:
        return np.mean([w.transform(points) for w in self.warps], axis=0)

    def jacobian(self, points: np.ndarray) -> np.ndarray:
        return np.mean([w.jacobian(points) for w in self.warps], axis=0)


def _check_warp(name: str, warp: object) -> Warp:
    if not isinstance(warp, Warp):
        raise InvalidInputError(f"{name}: expected a warp with .transform and .jacobian, got {type(warp).__name__}")
    return warp


def compose(f1: Warp, f2: Warp) -> ComposedWarp:
    """The warp x -> f2(f1(x))."""
    return ComposedWarp(_check_warp("f1", f1), _check_warp("f2", f2))


def warp_poses(warp: Warp, T_world_tool: np.ndarray) -> np.ndarray:
    """(T,4,4) poses pushed through a warp: p -> f(p), R -> nearest rotation (SVD, det +1) of J_f(p)·R."""
    _check_warp("warp", warp)
    T = np.asarray(T_world_tool, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InvalidInputError(f"T_world_tool: expected a (T, 4, 4) array of poses, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InvalidInputError("T_world_tool: contains NaN or inf")
    if not np.allclose(T[:, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InvalidInputError("T_world_tool: last row of every pose must be [0, 0, 0, 1]")
    out = np.zeros_like(T)
    if len(T) == 0:
        return out
    p = T[:, :3, 3]
    out[:, :3, 3] = warp.transform(p)
    out[:, :3, :3] = nearest_rotation(warp.jacobian(p) @ T[:, :3, :3])
    out[:, 3, 3] = 1.0
    return out
