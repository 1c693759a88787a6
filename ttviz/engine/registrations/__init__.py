"""The execution registrations a transfer can run, one module per method (as mink keeps one file per task):
`tps_rpm` (the paper's bidirectional TPS-RPM), `rope` (arc-length correspondences), `known` (the simulated ropes'
true correspondences). `method_named(policy.registration)` is the one place a registration name becomes code: the
engine's transfer (`ttviz.engine.transfer`), the app's views, `ttviz transfer` and the benches all go through it.

Here in the engine, not in `ttviz.registration`: a method is the policy's choice (`Policy.registration`) applied to
a library entry's cloud and rope nodes, while `ttviz.registration` stays the numpy + scipy math each one calls.
The names (`RegistrationMethod`, `check_name`) cost no import; the methods' modules (scipy) are imported by the
first `methods()` call, so `Policy` and the CLI's config classes name a method and stay light.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Literal, Protocol, get_args

from ttviz.errors import InvalidInputError

if TYPE_CHECKING:
    import numpy as np

    from ttviz.registration import Registration, RegistrationSettings

RegistrationMethod = Literal["tps_rpm", "rope", "known"]
NAMES: tuple[RegistrationMethod, ...] = get_args(RegistrationMethod)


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
        x_mass: np.ndarray | None = None,
        y_mass: np.ndarray | None = None,
    ) -> Registration:
        """Register cloud x (N, 3) of the rope with nodes x_nodes (V, 3) to cloud y (M, 3) (y_nodes: the test
        rope's (W, 3) nodes, where the method needs them) with `workers` threads; f: x -> y, corr (N, M).
        x_mass (N,), y_mass (M,): relative masses of x's and y's points (`tps_rpm_bij`); only "tps_rpm" weighs
        them, the other methods reject any."""
        ...


def reject_mass(name: RegistrationMethod, x_mass: object, y_mass: object) -> None:
    """An InvalidInputError unless x_mass and y_mass are None: method `name` has no masses to give points."""
    for field, mass, cloud in (("x_mass", x_mass, "source"), ("y_mass", y_mass, "test")):
        if mass is not None:
            raise InvalidInputError(
                f'{field}: registration "{name}" does not weigh the {cloud} cloud\'s points (only "tps_rpm" does); '
                "expected None"
            )


def check_name(name: object) -> RegistrationMethod:
    """`name` if it names a registration method, else an InvalidInputError listing them."""
    if name not in NAMES:
        raise InvalidInputError(f"registration: expected one of {NAMES}, got {name!r}")
    return name  # type: ignore[return-value]


@functools.cache
def methods() -> dict[RegistrationMethod, Method]:
    """Every method by its name, in `NAMES` order."""
    from ttviz.engine.registrations.known import Known
    from ttviz.engine.registrations.rope import RopeAware
    from ttviz.engine.registrations.tps_rpm import TpsRpm

    return {m.name: m for m in (TpsRpm(), RopeAware(), Known())}


def method_named(name: str) -> Method:
    """The registration method `name` (one of `NAMES`)."""
    return methods()[check_name(name)]


__all__ = ["NAMES", "Method", "RegistrationMethod", "check_name", "method_named", "methods", "reject_mass"]
