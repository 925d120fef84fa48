"""``oio-slam calibrate``: fit the range model on a rig with a source at a known position.

The arm carries the nose through points around the source (log-uniform distances, random
directions), reading while it moves and while it holds; every observation of the frontend is
paired with the distance from its sensor (forward kinematics of the joint state read in the
same step) to the source. The log-distance model rssi = A - 10 n log10(sqrt(d^2 + d0^2)) is
fitted with non-detections as censored (the Tobit fit of oio_slam.frontend.rssi) and the
residual correlation time measured per point; the result is written as a ``[log_distance_fit]``
TOML table, the format of oio_slam/data/calibration/*.toml.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from oio_slam.errors import ConfigError, MeasurementError

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibrationPlan:
    """The calibration motion.

    source_m: the source (e.g. an open vial) in the arm's base frame [m].
    n_points: points visited; hold_s: dwell at each [s]; max_move_s: give up reaching one [s].
    distance_range_m: (min, max) nose-source distance of the points, log-uniform [m].
    z_range_m: (min, max) height of the points [m] (keeps the fingertip off the table).
    baseline_s: readings first, at the start pose (off-plume: the MOX clean-air baseline).
    period_s: one read-observe step [s]. near_field_m / detect_ppm: the model fitted.
    """

    source_m: tuple[float, float, float]
    sensor: str = "mox"
    n_points: int = 12
    hold_s: float = 5.0
    max_move_s: float = 30.0
    distance_range_m: tuple[float, float] = (0.04, 0.6)
    z_range_m: tuple[float, float] = (0.03, 0.45)
    baseline_s: float = 3.0
    period_s: float = 0.5
    near_field_m: float = 0.05
    detect_ppm: float = 0.01
    seed: int = 0

    def __post_init__(self) -> None:
        if len(self.source_m) != 3 or not all(math.isfinite(v) for v in self.source_m):
            raise ConfigError(f"source_m must be 3 finite coordinates [m], got {self.source_m}")
        if self.sensor not in ("mox", "ec"):
            raise ConfigError(f"sensor must be 'mox' or 'ec', got {self.sensor!r}")
        if self.n_points < 2:
            raise ConfigError(
                f"n_points must be >= 2 (a fit needs 2+ distances), got {self.n_points}"
            )
        lo, hi = self.distance_range_m
        if not 0 < lo < hi:
            raise ConfigError(
                f"distance_range_m must be 0 < min < max, got {self.distance_range_m}"
            )
        if not self.z_range_m[0] < self.z_range_m[1]:
            raise ConfigError(f"z_range_m must be (min, max), got {self.z_range_m}")
        for name in ("hold_s", "max_move_s", "baseline_s", "period_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.near_field_m < 0 or self.detect_ppm < 0:
            raise ConfigError("near_field_m and detect_ppm must be >= 0")


@dataclass(frozen=True, slots=True)
class CalibrationData:
    """(N,) distances [m], rssi [dB] and point labels (0 = baseline) of every observation."""

    distances_m: np.ndarray
    rssi: np.ndarray
    runs: np.ndarray


def parse_point(text: str) -> tuple[float, float, float]:
    """'X,Y,Z' in metres -> a tuple. Raises ConfigError."""
    try:
        xyz = tuple(float(v) for v in text.split(","))
    except ValueError as e:
        raise ConfigError(f"--source-at {text!r}: use X,Y,Z in metres, e.g. 0.25,0.0,0.05") from e
    if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
        raise ConfigError(f"--source-at {text!r}: use X,Y,Z in metres, e.g. 0.25,0.0,0.05")
    return xyz


def collect(
    arm,
    nose,
    plan: CalibrationPlan,
    *,
    arm_model,
    frontend,
    now: Callable[[], float],
    sleep: Callable[[float], None] = time.sleep,
    rng: np.random.Generator | None = None,
) -> CalibrationData:
    """Run the calibration motion on ``arm`` (an Arm) reading ``nose`` (a Nose).

    arm_model: kinematics (IK of the points, FK of each reading). frontend: turns samples
    into Observations (rssi). now / sleep: the clock both devices stamp with [s].
    """
    rng = rng if rng is not None else np.random.default_rng(plan.seed)
    src = np.asarray(plan.source_m, dtype=np.float64)
    d_out: list[float] = []
    r_out: list[float] = []
    runs: list[int] = []

    def step(label: int) -> np.ndarray:
        t_next = now() + plan.period_s
        q = arm.read().q_rad
        sensors = arm_model.positions(q)[1:]
        for o in frontend.feed_many(nose.read()) + frontend.flush():
            if 0 <= o.sensor_id < len(sensors) and math.isfinite(o.rssi):
                d_out.append(float(np.linalg.norm(sensors[o.sensor_id] - src)))
                r_out.append(float(o.rssi))
                runs.append(label)
        sleep(max(0.0, t_next - now()))
        return q

    t_end = now() + plan.baseline_s
    q = arm.read().q_rad
    while now() < t_end:
        q = step(0)
    lo, hi = plan.distance_range_m
    for k in range(1, plan.n_points + 1):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        target = src + float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) * u
        target[2] = float(np.clip(target[2], *plan.z_range_m))
        q_goal = arm_model.ik(target, q, frame="nose").q_rad
        refused = getattr(arm, "refusals", 0)
        arm.command(q_goal)
        if getattr(arm, "refusals", 0) > refused:  # a GuardedArm held instead of moving
            logger.warning("calibration point %d refused by the safety checks: skipped", k)
            continue
        t_give_up = now() + plan.max_move_s
        while now() < t_give_up:
            q = step(k)
            if float(np.max(np.abs(q - q_goal))) < 0.02:
                break
        else:
            logger.warning(
                "calibration point %d not reached within %.0f s; holding where the arm is",
                k,
                plan.max_move_s,
            )
        t_hold = now() + plan.hold_s
        while now() < t_hold:
            q = step(k)
    return CalibrationData(np.array(d_out), np.array(r_out), np.array(runs))


def fit(data: CalibrationData, plan: CalibrationPlan):
    """The Tobit log-distance fit of ``data`` (a LogDistanceFit). Raises MeasurementError when
    there are too few detections (move the source closer, or hold longer)."""
    from oio_slam.frontend.rssi import fit_log_distance

    if data.rssi.size < 3:
        raise MeasurementError(
            f"calibration collected {data.rssi.size} readings: check that the sensor board "
            "streams and the source is open, or hold longer at each point (--hold-s)"
        )
    return fit_log_distance(
        data.distances_m,
        data.rssi,
        data.runs,
        near_field_m=plan.near_field_m,
        detect_ppm=plan.detect_ppm,
    )


def format_fit(result) -> str:
    """A, n with 1-sigma from the covariance, sigma, sample counts, correlation time."""
    sa, sn = (math.sqrt(max(v, 0.0)) for v in np.diag(result.cov))
    return (
        f"A = {result.a_db:.2f} +- {sa:.2f} dB, n = {result.n:.3f} +- {sn:.3f}, "
        f"sigma = {result.sigma_db:.2f} dB ({result.n_samples} readings, "
        f"{result.n_censored} censored, "
        f"correlation {result.correlation_readings:.1f} readings)"
    )


def calibrate(
    arm_url: str,
    nose_url: str,
    plan: CalibrationPlan,
    *,
    out_path: Path,
    calibration: Path | None = None,
    max_speed_deg_s: float | None = None,
    out: TextIO,
) -> int:
    """Open the arm and the board, run the motion, fit, write ``out_path``, print the fit."""
    from oio_slam.hardware.factory import open_arm, open_nose
    from oio_slam.kinematics import ArmModel
    from oio_slam.kinematics.safety import GuardedArm, SafetyChecker
    from oio_slam.trial import frontend_config

    t0 = time.monotonic()

    def now() -> float:
        return time.monotonic() - t0

    config = {} if max_speed_deg_s is None else {"max_speed_rad_s": math.radians(max_speed_deg_s)}
    arm_model = ArmModel.default()
    # every target checked before it is sent, the vial standing at the source
    checker = SafetyChecker(arm_model, vials_m=np.asarray(plan.source_m, dtype=float))
    arm = GuardedArm(open_arm(arm_url, calibration=calibration, config=config, clock=now), checker)
    nose = None
    try:
        nose = open_nose(nose_url, clock=now)
        data = collect(
            arm,
            nose,
            plan,
            arm_model=arm_model,
            frontend=_frontend(frontend_config(plan.sensor)),
            now=now,
        )
    finally:
        if nose is not None:
            nose.close()
        arm.close()
    result = fit(data, plan)
    header = (
        f"# written by oio-slam calibrate --sensor {plan.sensor} --source-at "
        f"{','.join(f'{v:g}' for v in plan.source_m)} --points {plan.n_points} "
        f"--hold-s {plan.hold_s:g}\n"
        f'sensor = "{plan.sensor}"  # the sensor kind this range model is for\n'
    )
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(header + result.to_toml())
    print(format_fit(result), file=out)
    print(f"wrote {out_path}", file=out)
    return 0


def _frontend(config):
    from oio_slam.frontend import Frontend

    return Frontend(config)
