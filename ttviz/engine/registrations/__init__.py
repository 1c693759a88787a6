"""The execution registrations a transfer can run, one module per method (as mink keeps one file per task):
`tps_rpm` (the paper's bidirectional TPS-RPM), `rope` (arc-length correspondences), `known` (the simulated ropes'
true correspondences). `method_named(policy.registration)` is the one place a registration name becomes code: the
engine's transfer (`ttviz.engine.transfer`), the app's views, `ttviz transfer` and the benches all go through it.

Here in the engine, not in `ttviz.registration`: a method is the policy's choice (`Policy.registration`) applied to
a library entry's cloud and rope nodes, while `ttviz.registration` stays the numpy + scipy math each one calls.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

from ttviz.engine.registrations.known import Known
from ttviz.engine.registrations.rope import RopeAware
from ttviz.engine.registrations.tps_rpm import TpsRpm
from ttviz.errors import InvalidInputError

if TYPE_CHECKING:
    import numpy as np

    from ttviz.engine.presets import RegistrationMethod
    from ttviz.registration import Registration, RegistrationSettings


class Method(Protocol):
    """An execution registration x -> y of a source rope (cloud and nodes known) onto a test cloud.

    name: the `Policy.registration` value. annealed: whether the fit runs the settings' annealing schedule (so
    the SELECTION schedule is a cheap preview of the EXECUTION fit); False: one fit at `settings.bend_final`.
    needs_test_nodes: whether `register` needs the test rope's nodes (only a simulator has them).
    """

    @property
    def name(self) -> RegistrationMethod: ...
    @property
    def annealed(self) -> bool: ...
    @property
    def needs_test_nodes(self) -> bool: ...

    def register(
        self,
        x: np.ndarray,
        x_nodes: np.ndarray,
        y: np.ndarray,
        *,
        settings: RegistrationSettings,
        y_nodes: np.ndarray | None = None,
        workers: int = 1,
    ) -> Registration:
        """Register cloud x (N, 3) of the rope with nodes x_nodes (V, 3) to cloud y (M, 3) (y_nodes: the test
        rope's (W, 3) nodes, where the method needs them) with `workers` threads; f: x -> y, corr (N, M)."""
        ...


METHODS: dict[RegistrationMethod, Method] = {m.name: m for m in (TpsRpm(), RopeAware(), Known())}


def method_named(name: str) -> Method:
    """The registration method `name` ("tps_rpm", "rope" or "known")."""
    try:
        return METHODS[name]  # type: ignore[index]
    except KeyError:
        raise InvalidInputError(f"registration: expected one of {tuple(METHODS)}, got {name!r}") from None


__all__ = ["METHODS", "Known", "Method", "RopeAware", "TpsRpm", "method_named"]
