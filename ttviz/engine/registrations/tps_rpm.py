"""The paper's execution registration: bidirectional TPS-RPM (SPEC §3), matching by proximity alone."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from ttviz.registration import tps_rpm_bij

if TYPE_CHECKING:
    import numpy as np

    from ttviz.registration import Registration, RegistrationSettings


@dataclass(frozen=True)
class TpsRpm:
    """`tps_rpm_bij` x -> y; the rope nodes are not used."""

    name: Literal["tps_rpm"] = "tps_rpm"
    annealed: bool = True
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
        return tps_rpm_bij(x, y, settings=settings, workers=workers, x_mass=x_mass, y_mass=y_mass)
