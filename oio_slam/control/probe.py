"""Settled probes about the best landmark: the active seeker's "probe" phase.

Next to a source a reading taken after the sensor has held still for the range model's
``settle_s`` varies by a dB or two, against 5-10 dB for one taken while moving
(:meth:`~oio_slam.models.rssi.RssiModel.sigma_at`); the information criterion rarely holds the
nose still that long. Once the best landmark is close to declarable (its largest sigma at most
``ProbePattern.start_sigma_m``), the probe visits a small pattern about it and holds at each
point until every sensor has given ``settled_readings`` settled readings there (the nose
enables one sensor per sensing action, so with two sensors a hold lasts about settle_s plus
two actions per settled reading of each), then moves on.

The pattern (``ProbePattern.layout``): "axes" (the default) is the landmark estimate, then
points ``offsets_m`` from it along each principal axis of its covariance, both signs, the most
uncertain axis first; "ring" is the estimate, then for each offset ``ring_points`` points on the
horizontal circle of that radius about it (in order around the circle, starting along the
horizontal part of the covariance's most uncertain axis), then with ``vertical`` the points that
far above and below it. ``include_estimate`` False leaves the estimate itself out. Each point
is taken from the estimate and covariance of the moment it is chosen (the probe re-centres on
the new estimate after every hold); after the last point a new round starts. A point the workspace
clips away by more than ``clip_tolerance_m``, the arm's reach map rules out, or that lies next
to a target the arm refused is skipped. A hold ends early after ``max_hold_s`` (an arm that
creeps never settles). A new best landmark, or the best landmark's sigma above start_sigma_m,
ends the phase; the next engagement starts the pattern again.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from oio_slam.control.policy_base import Command, PolicyInput
from oio_slam.errors import ConfigError
from oio_slam.models.rssi import STILL_RADIUS_M, StillTracker
from oio_slam.types import Landmark

if TYPE_CHECKING:
    from oio_slam.control.active import ActiveSeeker

logger = logging.getLogger(__name__)

#: ProbePattern.layout values
LAYOUTS = ("axes", "ring")


@dataclass(frozen=True, slots=True, kw_only=True)
class ProbePattern:
    """start_sigma_m: the probe phase runs while the best landmark's sigma_m (the root of its
    covariance's largest eigenvalue) is at most this [m] (a landmark is declarable, 95 % within
    10 cm, at about 0.036 m). offsets_m: the pattern's points lie this far from the estimate
    along each principal axis of its covariance, both signs [m] (after the estimate itself).
    settled_readings: hold at a point until every sensor has given this many settled readings
    there (still for at least the range model's settle_s; >= 1). max_hold_s: leave a point
    this long after choosing it whatever the readings [s]. clip_tolerance_m: skip a point the
    workspace moves by more than this [m]. layout: "axes" (the estimate, then +- each offset
    along each covariance axis) or "ring" (the estimate, then ring_points on the horizontal
    circle of each offset, then with vertical the points that far above and below; see the
    module docstring). include_estimate: the estimate itself is the round's first point."""

    start_sigma_m: float = 0.12
    offsets_m: tuple[float, ...] = (0.03,)
    settled_readings: int = 1
    max_hold_s: float = 12.0
    clip_tolerance_m: float = 0.01
    layout: str = "axes"
    ring_points: int = 6
    vertical: bool = True
    include_estimate: bool = True

    def __post_init__(self) -> None:
        for name in ("start_sigma_m", "max_hold_s", "clip_tolerance_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"ProbePattern.{name} must be positive, got {v!r}")
        if any(
            not (isinstance(r, int | float) and math.isfinite(r) and r > 0) for r in self.offsets_m
        ):
            raise ConfigError(
                f"ProbePattern.offsets_m must be positive distances [m], got {self.offsets_m!r}"
            )
        s = self.settled_readings
        if not (isinstance(s, int) and not isinstance(s, bool) and s >= 1):
            raise ConfigError(f"ProbePattern.settled_readings must be an integer >= 1, got {s!r}")
        if self.layout not in LAYOUTS:
            raise ConfigError(f"ProbePattern.layout must be one of {LAYOUTS}, got {self.layout!r}")
        n = self.ring_points
        if not (isinstance(n, int) and not isinstance(n, bool) and n >= 2):
            raise ConfigError(f"ProbePattern.ring_points must be an integer >= 2, got {n!r}")
        for name in ("vertical", "include_estimate"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(
                    f"ProbePattern.{name} must be true or false, got {getattr(self, name)!r}"
                )
        if not self.offsets_m and not self.include_estimate:
            raise ConfigError("ProbePattern: no offsets_m and include_estimate false: no points")

    @property
    def n_points(self) -> int:
        """Points in one round: the estimate (if included) and, per offset, two per axis
        ("axes") or ring_points plus two vertical ones ("ring", vertical)."""
        ring = self.ring_points + 2 * int(self.vertical)
        per_offset = 6 if self.layout == "axes" else ring
        return int(self.include_estimate) + per_offset * len(self.offsets_m)


def _covariance_axes(cov: np.ndarray) -> np.ndarray:
    """(3, 3) rows: the unit eigenvectors of cov, the largest eigenvalue first (the world axes
    for a covariance that is not finite)."""
    if not np.all(np.isfinite(cov)):
        return np.eye(3)
    lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
    return vec[:, np.argsort(lam)[::-1]].T


def _ring_start(axes: np.ndarray) -> float:
    """The ring's first azimuth [rad]: that of the horizontal part of the most uncertain axis
    with one (world x when every axis is vertical)."""
    for v in axes:
        if math.hypot(v[0], v[1]) > 1e-6:
            return math.atan2(v[1], v[0])
    return 0.0


def pattern_points(pattern: ProbePattern, lm: Landmark) -> np.ndarray:
    """(P, 3) one round of probe points about the landmark [m], P = pattern.n_points.

    "axes": the estimate, then for each offset the estimate +- offset along each eigenvector
    of its covariance, the largest eigenvalue first. "ring": the estimate, then for each
    offset ring_points points on the horizontal circle of that radius, in order around it
    from the azimuth of :func:`_ring_start`, then (vertical) the points offset above and below.
    Without include_estimate the estimate is left out."""
    centre = np.asarray(lm.position_m, dtype=float).reshape(3)
    axes = _covariance_axes(np.asarray(lm.covariance_m2, dtype=float).reshape(3, 3))
    pts = [centre] if pattern.include_estimate else []
    if pattern.layout == "axes":
        for r in pattern.offsets_m:
            for v in axes:
                pts += [centre + r * v, centre - r * v]
        return np.vstack(pts)
    az0 = _ring_start(axes)
    up = np.array([0.0, 0.0, 1.0])
    for r in pattern.offsets_m:
        az = az0 + 2.0 * np.pi * np.arange(pattern.ring_points) / pattern.ring_points
        ring = np.column_stack([np.cos(az), np.sin(az), np.zeros_like(az)])
        pts += list(centre + r * ring)
        if pattern.vertical:
            pts += [centre + r * up, centre - r * up]
    return np.vstack(pts)


@dataclass(slots=True)
class _Hold:
    """The point being probed: where, since when, and the settled readings taken there."""

    target_m: np.ndarray
    index: int  # its place in the pattern
    since_s: float
    settled: np.ndarray  # (S,) settled readings per sensor so far


class Probe:
    """The probe phase's state for one trial (see the module docstring). One per seeker."""

    def __init__(self, pattern: ProbePattern, settle_s: float, still_radius_m: float) -> None:
        self.pattern = pattern
        self.settle_s = float(settle_s)
        self._tracker = StillTracker(float(still_radius_m))
        self._landmark_j: int | None = None
        self._last_k: int | None = None
        self._next = 0  # the next pattern index to visit
        self._hold: _Hold | None = None
        self.n_holds = 0  # holds ended, settled or not
        self.n_settled_holds = 0  # holds that ended with every sensor's settled readings
        self.n_skipped = 0  # pattern points skipped (clipped, unreachable or refused)

    @classmethod
    def for_model(cls, pattern: ProbePattern, model) -> Probe:
        """A probe that takes the range model's settle_s and still_radius_m (4 s and
        STILL_RADIUS_M for a model without them)."""
        return cls(
            pattern,
            float(getattr(model, "settle_s", 4.0)),
            float(getattr(model, "still_radius_m", STILL_RADIUS_M)),
        )

    @property
    def engaged(self) -> bool:
        return self._landmark_j is not None

    def reset(self) -> None:
        """Forget the trial: the next engagement starts the pattern again."""
        self._disengage()
        self.n_holds = self.n_settled_holds = self.n_skipped = 0

    def _disengage(self) -> None:
        self._tracker.clear()
        self._landmark_j = None
        self._last_k = None
        self._next = 0
        self._hold = None

    def act(self, inp: PolicyInput, lm: Landmark, seeker: ActiveSeeker) -> Command | None:
        """The probe command for this action, or None when the phase does not run (the best
        landmark's sigma above start_sigma_m, or no pattern point is reachable)."""
        if lm.sigma_m > self.pattern.start_sigma_m:
            if self.engaged:
                logger.debug(
                    "step %d: probe ends, landmark %d sigma %.3f m", inp.k, lm.j, lm.sigma_m
                )
                self._disengage()
            return None
        if self._landmark_j != lm.j or self._last_k is None or inp.k != self._last_k + 1:
            # a new landmark, or the phase did not run last action: start again
            self._disengage()
            self._landmark_j = lm.j
        self._last_k = inp.k
        sensors = np.asarray(inp.world_t_sensors, dtype=float).reshape(-1, 3)
        self._tracker.add(inp.t_s, sensors)
        hold = self._hold
        if hold is not None:
            self._count_settled(inp, hold, len(sensors))
            done = bool(np.all(hold.settled >= self.pattern.settled_readings))
            if done or inp.t_s - hold.since_s >= self.pattern.max_hold_s:
                self.n_holds += 1
                self.n_settled_holds += int(done)
                self._next = hold.index + 1
                self._hold = hold = None
        if hold is None:
            hold = self._choose(inp, lm, seeker, len(sensors))
            if hold is None:
                return None
            self._hold = hold
        gain = float(seeker.landmark_information(hold.target_m[None, :], lm)[0])
        return Command(
            hold.target_m.copy(),
            frame="nose",
            phase="probe",
            expected_gain=gain / seeker.config.sensing_period_s,
            note=f"probe landmark {lm.j} point {hold.index}: settled "
            + "/".join(str(int(n)) for n in hold.settled),
        )

    def _count_settled(self, inp: PolicyInput, hold: _Hold, n_sensors: int) -> None:
        """Add this action's settled readings (finite, of a known sensor, still >= settle_s)."""
        for o in inp.observations:
            known = 0 <= o.sensor_id < n_sensors and math.isfinite(o.rssi)
            if known and self._tracker.still_s(o.sensor_id) >= self.settle_s:
                hold.settled[o.sensor_id] += 1

    def _choose(
        self, inp: PolicyInput, lm: Landmark, seeker: ActiveSeeker, n_sensors: int
    ) -> _Hold | None:
        """The next usable pattern point from index self._next, about the landmark as it is
        now (wrapping to a new round once); None when no point of a round is usable."""
        pts = pattern_points(self.pattern, lm)
        ok = self.usable(pts, inp, seeker)
        n = len(pts)
        for step in range(n):
            i = (self._next + step) % n
            if ok[i]:
                return _Hold(pts[i].copy(), i, inp.t_s, np.zeros(n_sensors, dtype=int))
            self.n_skipped += 1
        logger.debug("step %d: no probe point about landmark %d is reachable", inp.k, lm.j)
        return None

    def usable(self, points: np.ndarray, inp: PolicyInput, seeker: ActiveSeeker) -> np.ndarray:
        """(P,) which probe points (P, 3) [m] the nose can be sent to: inside the seeker's
        workspace (within clip_tolerance_m), reachable by its reach map from the current
        joints (where it has one and the joints are known), and not next to a refused target.
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        clipped = seeker.workspace.clip_many(pts)
        ok = np.linalg.norm(clipped - pts, axis=1) <= self.pattern.clip_tolerance_m
        ok &= ~seeker.excluded(pts)
        if seeker.reach is not None and inp.q_rad is not None:
            reachable, q = seeker.reach.solve(pts)
            t = seeker.reach.travel_time_s(np.asarray(inp.q_rad, float), q, pts)
            ok &= reachable & np.isfinite(t)
        return ok
