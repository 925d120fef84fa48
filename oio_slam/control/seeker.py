"""The landmark seeker: the policy behind ``--algo isam2`` and ``--algo ekf``.

Three phases, driven only by the estimator's landmark bank and the fingertip kinematics:

1. **Explore** while the bank has no credible landmark (:class:`oio_slam.control.sweep.
   ExplorationSweep`): sweep the sensor midpoint ("nose")
   across the shoulder-pan range at full joint speed (targets ``sweep_lead_rad`` ahead in
   azimuth), weaving in height and radius so that the range spheres are not all centred on
   one circle (a planar arc leaves a mirror ambiguity about its plane; the weave breaks it).
   The arm starts at a pan limit, so a sweep toward the other limit covers the workspace; at
   the far end (the azimuth limit, or no azimuth progress for two actions: the pan joint is at
   its limit before the nose reaches the workspace's edge) it sweeps back on the next lap's
   radius and height.
2. **Approach** once the best landmark's sigma (sqrt of the largest covariance eigenvalue)
   is below ``approach_sigma_m``: send the nose toward the landmark estimate. Each action
   chooses among a fan of candidate next points (toward the landmark, and toward it with
   lateral and vertical offsets) the one that maximises **expected information gain about the
   landmark plus progress toward it**. The gain of a range-type RSSI reading at sensor point
   p for a landmark l with covariance P is 0.5 log(1 + g^2 u' P u / sigma_rssi^2), with
   u = (l - p)/|l - p| and g = 10 n / (ln(10) |l - p|) the RSSI slope (sigma_rssi the sigma
   of one reading there, smaller near the source with a heteroscedastic model): readings close
   to the source and across the long axis of the covariance ellipsoid shrink it fastest (active
   sensing on the D-optimality criterion, one step ahead).
3. **Declare found** when the nose is within ``found_radius_m`` of the estimate and sigma is
   below ``found_sigma_m``; keep sensing and re-ranking (the bank may change its mind; the
   policy follows the new best landmark).
4. **Refute** a landmark the nose has reached when, after ``refute_after_steps`` actions
   there, no reading came within ``refute_margin_db`` of what the landmark's own model
   predicts at that distance (the RSSI model at the landmark's A): the source is not there.
   A refuted landmark is ignored from then on and exploration resumes (an overconfident
   estimate otherwise holds the arm at an empty spot until the time limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TypeGuard

import numpy as np

from oio_slam.control.policy_base import Command, PolicyInput, Workspace
from oio_slam.control.sweep import ExplorationSweep, SweepPattern
from oio_slam.errors import ConfigError
from oio_slam.models.rssi import RssiModel
from oio_slam.types import Landmark

_PROBE_DIRECTIONS = np.array(
    [v for v in np.vstack([np.eye(3), -np.eye(3)])]
    + [np.array([x, y, z]) / math.sqrt(3.0) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
)


@dataclass(frozen=True, slots=True, kw_only=True)
class SeekerConfig:
    """Distances [m], angles [rad]. step_m: how far ahead each approach target lies (about
    what the arm covers in one action at 10 deg/s per joint). sweep_lead_rad: how far ahead of
    the current azimuth the explore target is placed (enough to keep the pan joint at full
    speed). rssi: the calibrated RSSI model (information gain and refutation).
    probe_min_m / probe_max_m: radius range of the refine probes around a landmark;
    probe_max_steps: actions after which an unreached probe is replaced by another.
    approach_sigma_m / approach_exit_sigma_m: a landmark is approached once its sigma is below
    the first, and left only when it rises above the second (hysteresis)."""

    approach_sigma_m: float = 0.20
    approach_exit_sigma_m: float = 0.50
    min_observations: int = 4
    found_radius_m: float = 0.04
    found_sigma_m: float = 0.05
    step_m: float = 0.08
    sweep_lead_rad: float = 0.45
    sweep_r_m: tuple[float, ...] = (0.30, 0.22, 0.38, 0.30)
    sweep_z_m: tuple[float, ...] = (0.14, 0.24, 0.08, 0.30)
    weave_amplitude_m: float = 0.04
    weave_period_steps: int = 6
    # the fallback without a calibration: a 5 cm near field, as the calibrations have (the
    # far-field model over-predicts inside a plume's core)
    rssi: RssiModel = field(
        default_factory=lambda: RssiModel(n=1.5, sigma_db=3.0, near_field_m=0.05)
    )
    progress_weight: float = 1.0
    refute_after_steps: int = 4
    refute_margin_db: float = 6.0
    probe_min_m: float = 0.05
    probe_max_m: float = 0.10
    probe_max_steps: int = 4

    def __post_init__(self) -> None:
        for name in (
            "approach_sigma_m",
            "approach_exit_sigma_m",
            "found_radius_m",
            "found_sigma_m",
            "step_m",
            "sweep_lead_rad",
            "probe_min_m",
            "probe_max_m",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"SeekerConfig.{name} must be positive, got {v!r}")
        if self.approach_exit_sigma_m < self.approach_sigma_m:
            raise ConfigError("SeekerConfig.approach_exit_sigma_m must be >= approach_sigma_m")
        if not (isinstance(self.probe_max_steps, int) and self.probe_max_steps >= 1):
            raise ConfigError(
                "SeekerConfig.probe_max_steps must be an integer >= 1, "
                f"got {self.probe_max_steps!r}"
            )
        if len(self.sweep_r_m) != len(self.sweep_z_m) or not self.sweep_r_m:
            raise ConfigError("sweep_r_m and sweep_z_m need the same, non-zero length")


def information_gain(
    p_m: np.ndarray, landmark_m: np.ndarray, cov_m2: np.ndarray, *, model: RssiModel
) -> float:
    """Expected information [nats] one RSSI reading at p_m gives about the landmark (the
    model's slope along the line of sight, the sigma of one reading there: sigma_at of the
    root expected squared distance sqrt(d^2 + trace P), as factor_sigma_at takes it without
    the correlation discount; sigma_db at every point without a near sigma)."""
    d_vec = np.asarray(landmark_m) - np.asarray(p_m)
    d = max(float(np.linalg.norm(d_vec)), 0.02)  # epsilon at the source itself: no direction
    u = d_vec / d
    g = model.slope(d)
    cov = np.asarray(cov_m2, dtype=np.float64)
    s = model.sigma_db
    if model.heteroscedastic:
        s = model.sigma_at(math.sqrt(d * d + float(np.trace(cov))))
    return 0.5 * math.log1p(g * g * float(u @ cov @ u) / s**2)


class LandmarkSeeker:
    """Policy: explore until the bank is credible, then approach the best landmark."""

    def __init__(
        self,
        name: str = "isam2",
        config: SeekerConfig | None = None,
        workspace: Workspace | None = None,
    ) -> None:
        self.name = name
        self.config = config or SeekerConfig()
        self.workspace = workspace or Workspace()
        self._phase = "explore"
        c = self.config
        self._sweep = ExplorationSweep(
            SweepPattern(
                lead_rad=c.sweep_lead_rad,
                r_m=c.sweep_r_m,
                z_m=c.sweep_z_m,
                weave_amplitude_m=c.weave_amplitude_m,
                weave_period_steps=c.weave_period_steps,
            ),
            self.workspace,
        )
        self._refuted: set[int] = set()
        self._at_lm: dict[int, list[float]] = {}
        self._probe: tuple[int, np.ndarray] | None = None
        self._probe_steps = 0
        self._engaged: int | None = None

    @property
    def phase(self) -> str:
        return self._phase

    def reset(self, world_t_ee0: np.ndarray, rng: np.random.Generator) -> None:
        self._sweep.reset(world_t_ee0)
        self._phase = "explore"
        self._rng = rng
        self._refuted = set()
        self._at_lm = {}
        self._probe = None
        self._probe_steps = 0
        self._engaged = None

    def _credible(self, best: Landmark | None) -> TypeGuard[Landmark]:
        """Approach once sigma <= approach_sigma_m; keep approaching the same landmark while
        sigma <= approach_exit_sigma_m (hysteresis: a plume landmark's marginal sigma swings
        between linearisations along its range ridge, measured 0.17-0.69 m on consecutive
        steps with the error steady at ~0.1 m, and a single threshold turned the arm back and
        forth)."""
        c = self.config
        if best is None or best.n_observations < c.min_observations:
            return False
        limit = c.approach_exit_sigma_m if best.j == self._engaged else c.approach_sigma_m
        return best.sigma_m <= limit

    def act(self, inp: PolicyInput) -> Command:
        nose = inp.world_t_sensors.mean(axis=0)
        best = None
        if inp.bank is not None:
            best = next((lm for lm in inp.bank.landmarks if lm.j not in self._refuted), None)
        if self._credible(best):
            self._check_refuted(inp, nose, best)
            if best.j not in self._refuted:
                self._sweep.restart()  # the sweep's progress check restarts when it resumes
                self._engaged = best.j
                return self._approach(inp, nose, best)
        self._engaged = None
        self._phase = "explore"
        return self._explore(inp, nose)

    def _check_refuted(self, inp: PolicyInput, nose: np.ndarray, best: Landmark) -> None:
        c = self.config
        if float(np.linalg.norm(nose - best.position_m)) > 2 * c.found_radius_m:
            return
        margins = self._at_lm.setdefault(best.j, [])
        for o in inp.observations:
            if 0 <= o.sensor_id < len(inp.world_t_sensors):
                d = float(np.linalg.norm(inp.world_t_sensors[o.sensor_id] - best.position_m))
                margins.append(o.rssi - c.rssi.predict(d, best.source_strength))
        if len(margins) >= c.refute_after_steps and max(margins) < -c.refute_margin_db:
            self._refuted.add(best.j)
            self._phase = "explore"

    # ---- phases -------------------------------------------------------------------------------
    def _explore(self, inp: PolicyInput, nose: np.ndarray) -> Command:
        target = self._sweep.next_target(inp.k, nose)
        return Command(target, done=False, note=f"explore lap {self._sweep.lap}", frame="nose")

    def _probe_point(
        self, best: Landmark, nose: np.ndarray, avoid: np.ndarray | None = None
    ) -> np.ndarray:
        """Refine: readings from one spot cannot tell range from source strength (with the nose
        resting on a wrong landmark it slid along with a weaker A and its covariance kept
        shrinking: measured, NEES 1.8 -> 99 in a 20 s dwell; the estimators' near field now bounds
        what each such reading says). So the nose probes a shell around the landmark (radius
        between probe_min_m and probe_max_m, about the landmark's sigma) at the point of largest
        information gain, never the spot it stands on: readings at several distances pin A and
        the position, or refute the landmark."""
        c, ws = self.config, self.workspace
        r = min(max(best.sigma_m, c.probe_min_m), c.probe_max_m)
        best_gain, best_p = -math.inf, None
        for u in _PROBE_DIRECTIONS:
            p = ws.clip(best.position_m + r * u)
            if float(np.linalg.norm(p - nose)) < 0.5 * r:
                continue
            if avoid is not None and float(np.linalg.norm(p - avoid)) < 0.5 * r:
                continue  # the previous probe: reached already, or not reachable
            gain = information_gain(p, best.position_m, best.covariance_m2, model=c.rssi)
            if gain > best_gain:
                best_gain, best_p = gain, p
        return ws.clip(best.position_m) if best_p is None else best_p

    def _approach(self, inp: PolicyInput, nose: np.ndarray, best: Landmark) -> Command:
        c, ws = self.config, self.workspace
        goal = ws.clip(best.position_m)
        to_goal = goal - nose
        dist = float(np.linalg.norm(to_goal))
        if (
            self._probe is not None
            and self._probe[0] == best.j
            and self._probe_steps < c.probe_max_steps
            and float(np.linalg.norm(self._probe[1] - nose)) > c.found_radius_m
        ):
            self._probe_steps += 1
            return Command(
                self._probe[1],
                done=False,
                note=f"refine: probe around landmark {best.j} sigma {best.sigma_m:.3f} m",
                frame="nose",
            )
        if dist <= c.found_radius_m or (self._probe is not None and self._probe[0] == best.j):
            if best.sigma_m <= c.found_sigma_m:
                self._phase = "found"
                self._probe = None
                return Command(
                    goal,
                    done=True,
                    note=f"found: landmark {best.j} sigma {best.sigma_m:.3f} m",
                    frame="nose",
                    declared_position_m=best.position_m,
                    declared_covariance_m2=best.covariance_m2,
                    phase="declare",
                )
            self._phase = "refine"
            prev = self._probe[1] if self._probe is not None and self._probe[0] == best.j else None
            p = self._probe_point(best, nose, avoid=prev)
            self._probe = (best.j, p)
            self._probe_steps = 0  # a probe the arm cannot reach is given up after probe_max_steps
            return Command(
                p,
                done=False,
                note=f"refine: probe around landmark {best.j} sigma {best.sigma_m:.3f} m",
                frame="nose",
            )
        self._probe = None
        self._phase = "approach"
        u = to_goal / dist
        step = min(c.step_m, dist)
        # a fan of candidates: straight, and offset across the approach direction
        side = np.cross(u, [0.0, 0.0, 1.0])
        if np.linalg.norm(side) < 1e-6:
            side = np.array([1.0, 0.0, 0.0])
        side /= np.linalg.norm(side)
        up = np.cross(side, u)
        best_score, best_p = -math.inf, goal if dist <= step else nose + u * step
        for a in (0.0, 0.5, -0.5):
            for b in (0.0, 0.5, -0.5):
                direction = u + a * side + b * up
                p = ws.clip(nose + step * direction / np.linalg.norm(direction))
                gain = information_gain(p, best.position_m, best.covariance_m2, model=c.rssi)
                progress = (dist - float(np.linalg.norm(goal - p))) / step
                score = gain + c.progress_weight * progress
                if score > best_score:
                    best_score, best_p = score, p
        return Command(
            best_p,
            done=False,
            note=f"approach landmark {best.j} sigma {best.sigma_m:.3f} m",
            frame="nose",
        )
