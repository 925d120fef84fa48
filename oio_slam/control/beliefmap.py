"""RSSI-inspired belief maps (sphere trilateration): the paper's Experiment 2.

Every sensing action with a usable range gives one belief sphere: centre = the mean position of
the sensors that observed, radius = their mean range. With two sensors the paper's window is
used: the larger range is the upper bound, the smaller the lower bound, the mean the radius; the
half-width (floored at ``min_sigma_m``) is the sphere's 1-sigma. With one sensor the frontend's
``range_sigma_m`` is. Only the last ``n_spheres`` (5) spheres are kept, so stale belief about a
moving plume is forgotten.

:func:`oio_slam.models.geometry.trilaterate` (least squares, no I/O):

1. Linearise: subtracting the mean sphere equation, ``2 (c_i - c_mean) . x = |c_i|^2 - r_i^2 -
   mean(|c|^2 - r^2)`` (weighted by 1 / sigma_i^2).
2. SVD of that system. Collinear centres: no fix (a circle of solutions). Centres (nearly)
   coplanar, always the case with three spheres: the solution line is ``x_p + t n`` with ``n``
   the weak direction; the spheres give a quadratic in t whose two roots are the mirror pair
   (the two points reflected through the plane of the centres). When the spheres do not quite
   meet the roots are complex and both candidates collapse to the closest point.
3. With non-coplanar centres the full least-squares point is tried; it is the single point
   ("Voronoi vertex") when its normalised RMS residual is at most ``max_rms``, otherwise the
   evidence is inconsistent and the pair (along the weakest direction) is kept instead.
4. Each candidate is refined by Gauss-Newton on the range residuals (|x - c_i| - r_i) / sigma_i.

The policy: no usable sphere yet, sweep in azimuth (as the gradient follower); one or two
spheres, or degenerate geometry, probe with short moves along alternating axes so the next
spheres are not collinear; three or more spheres without a plausible fix, keep sweeping (its
arc adds geometry). Candidates the nose cannot reach (farther than ``outside_margin_m`` outside
the workspace, e.g. the mirror point under the table) are dropped. A pair: head for one (chosen
with the generator) and switch to the other when the filtered RSSI falls; a single consistent
point: head for it. "Head for" moves the nose (the mean sensor position, where success is
scored) one step toward the point; the fingertip target keeps the current fingertip-to-nose
offset. While moving straight at a candidate the newest centres become collinear; the last fix
is then kept for up to ``keep_fix_steps`` actions. Spheres older than ``sphere_ttl_steps``
actions are forgotten (with the five-sphere window, the paper's "forget" for a moving plume);
arrived at a point whose fixes do not agree, all spheres are forgotten and the sweep
resumes.

Declaration (the rule a user of sphere trilateration would use: "the spheres meet at one
point and I am there"): the last ``declare_fixes`` fixes (the candidate headed for, one per
action with a fix) lie within ``declare_spread_m`` of their mean (the intersection is tight:
its spread below the success radius), and the nose is within ``arrive_m`` of that mean. The
declared position is the mean, its covariance the fixes' scatter (floored at ``min_sigma_m``).
A flat field gives no usable sphere, so it never declares.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from oio_slam.control.gradient import (
    SensorFilters,
    SweepSearch,
    config_from_mapping,
    cylindrical_step,
    ee_target_for_nose,
    nose_position,
)
from oio_slam.control.policy_base import Command, PolicyInput, Workspace
from oio_slam.errors import ConfigError
from oio_slam.models.geometry import NO_FIX as _NONE
from oio_slam.models.geometry import Fix, trilaterate
from oio_slam.types import Observation

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Sphere:
    """One belief sphere: centre_m (3,) [m], radius_m [m], sigma_m its 1-sigma [m].

    lower_m / upper_m: the two-sensor window (equal to radius_m with one sensor).
    """

    t_s: float
    centre_m: np.ndarray
    radius_m: float
    sigma_m: float
    lower_m: float
    upper_m: float


def sphere_from_observations(
    observations: tuple[Observation, ...],
    world_t_sensors: np.ndarray,
    world_t_ee: np.ndarray,
    *,
    max_range_m: float,
    min_sigma_m: float,
) -> tuple[Sphere | None, int]:
    """This step's belief sphere and the number of observations dropped.

    Usable: warm, finite positive range and sigma, range <= max_range_m (farther means "no
    signal": the clean-air reading maps to a huge range).
    """
    sensors = np.asarray(world_t_sensors, dtype=np.float64).reshape(-1, 3)
    by_sensor: dict[int, list[Observation]] = {}
    dropped = 0
    for o in observations:
        ok = (
            o.warm
            and math.isfinite(o.range_m)
            and math.isfinite(o.range_sigma_m)
            and 0 < o.range_m <= max_range_m
            and o.range_sigma_m > 0
        )
        if not ok:
            dropped += 1
            continue
        by_sensor.setdefault(o.sensor_id, []).append(o)
    if not by_sensor:
        return None, dropped
    centres, ranges, sigmas = [], [], []
    for sid, obs in sorted(by_sensor.items()):
        pos = sensors[sid] if 0 <= sid < sensors.shape[0] else np.asarray(world_t_ee, float)
        centres.append(pos)
        ranges.append(float(np.mean([o.range_m for o in obs])))
        sigmas.append(float(np.mean([o.range_sigma_m for o in obs])))
    lower, upper = min(ranges), max(ranges)
    if len(ranges) >= 2:
        sigma = max(0.5 * (upper - lower), min_sigma_m)
    else:
        sigma = max(sigmas[0], min_sigma_m)
    t = max(o.t_s for obs in by_sensor.values() for o in obs)
    return (
        Sphere(
            t_s=t,
            centre_m=np.mean(centres, axis=0),
            radius_m=float(np.mean(ranges)),
            sigma_m=sigma,
            lower_m=lower,
            upper_m=upper,
        ),
        dropped,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class BeliefMapConfig:
    """Belief-map policy settings.

    n_spheres: spheres kept (the paper: 5). step_m / max_azimuth_step_rad: as the gradient
    follower. max_range_m: ranges beyond this mean "no signal" [m]. min_sigma_m: floor of a
    sphere's 1-sigma [m]. max_rms: normalised residual a single point must reach.
    outside_margin_m: a candidate farther than this outside the workspace is implausible [m]
        (dropped; the nose sits ~10 cm beyond the fingertip, hence the default).
    sphere_ttl_steps: a sphere older than this many actions is forgotten.
    keep_fix_steps: actions a fix is kept while the geometry is degenerate.
    min_commit_steps: actions toward a candidate before a falling RSSI may switch it.
    arrive_m / dwell_steps: a nose within arrive_m of its goal for dwell_steps actions has
        arrived; the policy never sees ground truth, so if the trial goes on the spheres were
        wrong: they are forgotten and the sweep resumes.
    rings: the search rings (r_frac, z_frac) when there is no signal.
    declare_fixes / declare_spread_m: the declaration rule (module docstring): this many
        recent fixes within this distance of their mean [m], and the nose at it.
    """

    n_spheres: int = 5
    step_m: float = 0.04
    max_azimuth_step_rad: float = 0.17
    max_range_m: float = 1.5
    min_sigma_m: float = 0.01
    max_rms: float = 2.0
    collinear_tol: float = 0.05
    coplanar_tol: float = 0.15
    outside_margin_m: float = 0.10
    sphere_ttl_steps: int = 10
    keep_fix_steps: int = 8
    min_commit_steps: int = 2
    arrive_m: float = 0.03
    dwell_steps: int = 3
    window: int = 5
    rings: tuple[tuple[float, float], ...] = ((0.5, 0.3), (0.85, 0.3), (0.5, 0.7), (0.15, 0.5))
    declare_fixes: int = 4
    declare_spread_m: float = 0.05

    def __post_init__(self) -> None:
        if not (isinstance(self.declare_fixes, int) and self.declare_fixes >= 2):
            raise ConfigError("declare_fixes must be an integer >= 2")
        if not (math.isfinite(self.declare_spread_m) and self.declare_spread_m > 0):
            raise ConfigError("declare_spread_m must be a positive finite number")
        if self.n_spheres < 3:
            raise ConfigError("n_spheres must be >= 3 (three spheres give the mirror pair)")
        for name in ("step_m", "max_azimuth_step_rad", "max_range_m", "min_sigma_m", "max_rms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {v!r}")
        if not (0 < self.collinear_tol < 1 and 0 < self.coplanar_tol < 1):
            raise ConfigError("collinear_tol and coplanar_tol must be in (0, 1)")
        if not (math.isfinite(self.outside_margin_m) and self.outside_margin_m >= 0):
            raise ConfigError("outside_margin_m must be finite and >= 0")
        if self.sphere_ttl_steps < 1:
            raise ConfigError("sphere_ttl_steps must be >= 1")
        if self.keep_fix_steps < 0 or self.min_commit_steps < 0 or self.window < 1:
            raise ConfigError("keep_fix_steps, min_commit_steps >= 0 and window >= 1")
        if not (math.isfinite(self.arrive_m) and self.arrive_m > 0) or self.dwell_steps < 1:
            raise ConfigError("arrive_m must be > 0 and dwell_steps >= 1")
        rings = tuple(tuple(float(v) for v in ring) for ring in self.rings)
        if not rings or any(len(g) != 2 or not all(0 <= v <= 1 for v in g) for g in rings):
            raise ConfigError("rings must be (r_frac, z_frac) pairs in [0, 1]")
        object.__setattr__(self, "rings", rings)

    @classmethod
    def from_mapping(cls, data: dict) -> BeliefMapConfig:
        """From a parsed TOML table, e.g. ``[control.beliefmap]``."""
        return config_from_mapping(cls, data)


# Probe order while spheres are too few or collinear: alternate the three axes.
_PROBE = (4, 2, 0, 5, 3, 1)


class BeliefMapPolicy:
    """Experiment 2: trilaterate the last five RSSI spheres and head for a candidate."""

    name = "beliefmap"

    def __init__(self, config: BeliefMapConfig | None = None, workspace: Workspace | None = None):
        self.config = config or BeliefMapConfig()
        self.workspace = workspace or Workspace()
        c = self.config
        self._search = SweepSearch(
            self.workspace,
            step_m=c.step_m,
            max_azimuth_step_rad=c.max_azimuth_step_rad,
            rings=c.rings,
        )
        # "RSSI falls" = the filtered, per-sensor-baselined RSSI falls (the sensors alternate).
        self._filter = SensorFilters(
            window=c.window, n_baseline=2, detect_margin_db=0.0, detect_sigmas=0.0
        )
        self.reset(np.array([0.25, 0.0, 0.2]), np.random.default_rng(0))

    def reset(self, world_t_ee0: np.ndarray, rng: np.random.Generator) -> None:
        p0 = np.asarray(world_t_ee0, dtype=float).reshape(3)
        self._rng = rng
        self.spheres: deque[Sphere] = deque(maxlen=self.config.n_spheres)
        self._sphere_k: deque[int] = deque(maxlen=self.config.n_spheres)
        self._search.reset(p0, rng)
        self._filter.reset()
        self.n_dropped = 0
        self.fix: Fix = _NONE
        self._fix_age = 0
        self.goal: np.ndarray | None = None
        self._commit = 0
        self._probe = 0
        self._dwell = 0
        self.n_forgotten = 0
        self.mode = "search"
        self.recent_fixes: deque[np.ndarray] = deque(maxlen=self.config.declare_fixes)
        self.declared: np.ndarray | None = None
        self._declared_cov: np.ndarray | None = None

    def _tight(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(mean (3,), covariance (3, 3)) of the recent fixes when they agree, else None."""
        c = self.config
        if len(self.recent_fixes) < c.declare_fixes:
            return None
        pts = np.array(self.recent_fixes)
        mean = pts.mean(axis=0)
        if float(np.max(np.linalg.norm(pts - mean, axis=1))) > c.declare_spread_m:
            return None
        cov = np.cov(pts.T, bias=True) + c.min_sigma_m**2 * np.eye(3)
        return mean, cov

    def _declare(self, inp: PolicyInput) -> Command:
        p = np.asarray(inp.world_t_ee, dtype=float).reshape(3)
        return Command(
            self.workspace.clip(p),
            done=True,
            declared_position_m=self.declared,
            declared_covariance_m2=self._declared_cov,
            phase="declare",
            note=f"declare: {len(self.recent_fixes)} fixes agree, the nose is there",
        )

    def _plausible(self, p: np.ndarray) -> bool:
        return float(np.linalg.norm(self.workspace.clip(p) - p)) <= self.config.outside_margin_m

    def _plausible_only(self, fix: Fix) -> Fix:
        """Drop candidates the arm cannot bring the nose to (e.g. the mirror under the table)."""
        if fix.kind == "none":
            return fix
        keep = [i for i in range(fix.points_m.shape[0]) if self._plausible(fix.points_m[i])]
        if not keep:
            return _NONE
        return Fix(fix.kind, fix.points_m[keep], fix.rms[keep])

    def _choose(self, fix: Fix) -> np.ndarray:
        """Candidate to head for: keep following the one nearest the current goal."""
        pts = fix.points_m
        if fix.kind == "single":
            return pts[0]
        if self.goal is not None:
            return pts[int(np.argmin(np.linalg.norm(pts - self.goal, axis=1)))]
        ok = [i for i in range(len(pts)) if self._plausible(pts[i])]
        pool = ok or list(range(len(pts)))
        return pts[pool[int(self._rng.integers(len(pool)))]]

    def _other(self, fix: Fix) -> np.ndarray | None:
        if fix.kind != "pair" or self.goal is None:
            return None
        pts = fix.points_m
        other = pts[int(np.argmax(np.linalg.norm(pts - self.goal, axis=1)))]
        if np.linalg.norm(other - self.goal) < 1e-3:
            return None
        return other

    def _toward(self, inp: PolicyInput, goal: np.ndarray) -> np.ndarray:
        """Fingertip target moving the nose (mean sensor position) one step toward goal."""
        nose = nose_position(inp)
        d = goal - nose
        n = float(np.linalg.norm(d))
        if n > self.config.step_m:
            d = d * (self.config.step_m / n)
        return ee_target_for_nose(inp, nose + d, self.workspace)

    def act(self, inp: PolicyInput) -> Command:
        c = self.config
        if self.declared is not None:  # asked again after a declaration: repeat it
            return self._declare(inp)
        p = np.asarray(inp.world_t_ee, dtype=float).reshape(3)
        sphere, dropped = sphere_from_observations(
            inp.observations,
            inp.world_t_sensors,
            p,
            max_range_m=c.max_range_m,
            min_sigma_m=c.min_sigma_m,
        )
        if dropped:
            self.n_dropped += dropped
            logger.debug("beliefmap: dropped %d unusable observations at k=%d", dropped, inp.k)
        falling = False
        st, _ = self._filter.update(inp.observations)
        if st is not None:
            falling = st.delta < 0
        if sphere is not None:
            self.spheres.append(sphere)
            self._sphere_k.append(inp.k)
        while self._sphere_k and inp.k - self._sphere_k[0] > c.sphere_ttl_steps:
            self.spheres.popleft()  # stale belief: the plume has moved on
            self._sphere_k.popleft()
        if self.goal is not None and np.linalg.norm(nose_position(inp) - self.goal) <= c.arrive_m:
            self._dwell += 1
        else:
            self._dwell = 0
        tight = self._tight()
        if tight is not None and np.linalg.norm(nose_position(inp) - tight[0]) <= c.arrive_m:
            self.declared, self._declared_cov = tight
            return self._declare(inp)
        if self._dwell >= c.dwell_steps:
            # Arrived and the trial goes on: the belief was wrong (a plume that moved, ranges off
            # calibration). Forget it and sweep again from here.
            self.spheres.clear()
            self._sphere_k.clear()
            self.fix, self.goal, self._dwell = _NONE, None, 0
            self.recent_fixes.clear()
            self.n_forgotten += 1
            self._search.reset(nose_position(inp), self._rng)
            target = ee_target_for_nose(
                inp, self._search.next_target(nose_position(inp)), self.workspace
            )
            return Command(target, note="arrived, nothing found: forget the spheres, search")
        if not self.spheres:
            self.mode = "search"
            target = ee_target_for_nose(
                inp, self._search.next_target(nose_position(inp)), self.workspace
            )
            return Command(target, note="search: no sphere")
        fix = _NONE
        if sphere is not None and len(self.spheres) >= 3:
            sp = list(self.spheres)
            fix = trilaterate(
                np.array([q.centre_m for q in sp]),
                np.array([q.radius_m for q in sp]),
                np.array([q.sigma_m for q in sp]),
                collinear_tol=c.collinear_tol,
                coplanar_tol=c.coplanar_tol,
                max_rms=c.max_rms,
            )
            fix = self._plausible_only(fix)
        if fix.kind != "none":
            self.fix = fix
            self._fix_age = 0
        else:
            self._fix_age += 1
            if self._fix_age > c.keep_fix_steps:
                self.fix = _NONE
                self.goal = None
                self.recent_fixes.clear()
        if self.fix.kind == "none" and len(self.spheres) >= 3:
            # Enough spheres but no plausible fix: keep sweeping (its arc adds geometry).
            self.mode = "search"
            target = ee_target_for_nose(
                inp, self._search.next_target(nose_position(inp)), self.workspace
            )
            return Command(target, note=f"search: {len(self.spheres)} spheres, no fix")
        if self.fix.kind == "none":
            self.mode = "probe"
            d = _PROBE[self._probe % len(_PROBE)]
            self._probe += 1
            target = cylindrical_step(
                p,
                d,
                step_m=c.step_m,
                max_azimuth_step_rad=c.max_azimuth_step_rad,
                workspace=self.workspace,
            )
            return Command(target, note=f"probe: {len(self.spheres)} spheres")
        self.mode = self.fix.kind
        if self.goal is None:
            self.goal = self._choose(self.fix)
            self._commit = 0
        else:
            # Re-anchor the goal on the newest fix (same candidate: the nearest one).
            self.goal = self._choose(self.fix) if fix.kind != "none" else self.goal
            self._commit += 1
        if fix.kind != "none":
            self.recent_fixes.append(self.goal.copy())
        note = f"{self.mode}: toward candidate"
        if falling and self._commit >= c.min_commit_steps:
            other = self._other(self.fix)
            if other is not None:
                self.goal = other
                self._commit = 0
                self.recent_fixes.clear()
                note = "pair: RSSI fell, switch to the mirror candidate"
        return Command(self._toward(inp, self.goal), note=note)
