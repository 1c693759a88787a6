"""Rope-aware execution registration (`ttviz.registration.rope_registration`): correspondences by arc-length
fraction that do not slide along the rope. The source's rope nodes give its cloud's exact order, so only the test
cloud is read as a curve."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from ttviz.engine.registrations import reject_mass
from ttviz.registration import order_from_nodes, rope_registration

if TYPE_CHECKING:
    import numpy as np

    from ttviz.registration import Registration, RegistrationSettings


@dataclass(frozen=True)
class RopeAware:
    """`rope_registration` x -> y with x ordered by x_nodes (no point masses). Not annealed: its TPS-RPM
    cross-check only orients the test cloud's reading, and the warp is one fit at `settings.bend_final`."""

    name: Literal["rope"] = "rope"
    annealed: bool = False
    needs_test_nodes: bool = False

    def register(
        self,
        x: np.ndarray,
        x_nodes: np.ndarray,
        y: np.ndarray,
        *,
        settings: RegistrationSettings,
        y_nodes: np.ndarray | None = None,
        workers: int = 1,
        x_mass: np.ndarray | None = None,
        y_mass: np.ndarray | None = None,
    ) -> Registration:
        reject_mass(self.name, x_mass, y_mass)
        x_order = order_from_nodes(x, x_nodes)
        return rope_registration(x, y, settings=settings, x_order=x_order, workers=workers)
