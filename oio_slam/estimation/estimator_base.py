"""The Estimator protocol: every estimator (iSAM2, batch LM, EKF) takes the same steps."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from oio_slam.types import LandmarkBank, LandmarkProposal, Step


@runtime_checkable
class Estimator(Protocol):
    name: str

    def add_step(self, step: Step) -> None:
        """Add time step k: its odometry (from k-1) and its observations."""
        ...

    def bank(self) -> LandmarkBank:
        """The current landmark bank, ranked best first."""
        ...


@runtime_checkable
class SeedableEstimator(Estimator, Protocol):
    """An estimator that also takes landmark hypotheses from outside its own readings."""

    def propose(self, proposal: LandmarkProposal) -> int | None:
        """Seed a landmark at the proposal's prior; its index j, or None when rejected."""
        ...
