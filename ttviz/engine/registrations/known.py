"""The oracle execution registration (`ttviz.registration.known_registration`, the paper's Fig. 4(c)): the true
correspondences of two ropes whose nodes are known. Only a simulated test rope has nodes, so a scan cannot use it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from ttviz.engine.registrations import reject_mass
from ttviz.errors import InvalidInputError
from ttviz.registration import known_registration

if TYPE_CHECKING:
    import numpy as np

    from ttviz.registration import Registration, RegistrationSettings


@dataclass(frozen=True)
class Known:
    """`known_registration` x -> y on both ropes' nodes (y's taken in the end-to-end order nearer x's); no point
    masses."""

    name: Literal["known"] = "known"
    annealed: bool = False
    needs_test_nodes: bool = True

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
        if y_nodes is None:
            raise InvalidInputError(
                'registration "known": needs the test rope\'s nodes, which only a simulated rope has (use "tps_rpm" '
                'or "rope" for a scan)'
            )
        return known_registration(x, x_nodes, y, y_nodes, settings=settings)
