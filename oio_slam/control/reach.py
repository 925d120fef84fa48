"""Where the arm can put the nose, and how long it takes to get there.

:class:`ReachMap` answers, for many candidate nose targets at once, "can the arm reach it
within its joint limits, with which joint vector, and how long does the jerk-limited move
from the current joints take". It is the arm's inverse kinematics by table: forward kinematics
(Pinocchio) over a grid of the joints that move the tool point in the arm's vertical plane,
the base yaw (``ArmModel.facing_joint``) then turning that plane toward the target, as the
loop's IK does (the arm reaches forward, never folded back over its base). A candidate is
reachable when its (radius from the yaw axis, height) bin holds a sampled configuration;
its joint vector is that configuration's, its yaw the facing angle. The loop still solves the
exact IK for the target chosen; the table keeps the planner from choosing targets the arm
cannot reach and prices each by its real travel time.

Travel time: rest to rest, each joint under the same velocity, acceleration and jerk limits
(the paper's 10 deg/s, 700 deg/s^2, 300 deg/s^3, :class:`~oio_slam.kinematics.MotionLimits`),
synchronised to the slowest joint, as the arm's trajectory generator moves
(:func:`rest_to_rest_time_s` equals Ruckig's duration for such moves).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oio_slam.errors import ConfigError
from oio_slam.kinematics import ArmModel, MotionLimits


def rest_to_rest_time_s(dq_rad: np.ndarray, limits: MotionLimits) -> np.ndarray:
    """(...,) duration [s] of time-synchronised rest-to-rest moves by joint steps dq_rad
    (..., J) [rad]: the slowest joint's third-order (jerk-limited) profile."""
    d = np.abs(np.asarray(dq_rad, dtype=np.float64))
    v, a, j = limits.v_rad_s, limits.a_rad_s2, limits.j_rad_s3

    def t_acc(vp: np.ndarray) -> np.ndarray:
        # time to reach peak velocity vp from rest (acceleration limit reached or not)
        return np.where(vp >= a * a / j, vp / a + a / j, 2.0 * np.sqrt(np.maximum(vp, 0.0) / j))

    ta_v = float(t_acc(np.array(v)))
    cruise = d >= v * ta_v  # the joint reaches the velocity limit
    # no cruise: the peak velocity vp with vp * t_acc(vp) = d
    vp1 = (d * math.sqrt(j) / 2.0) ** (2.0 / 3.0)  # acceleration limit not reached
    vp2 = 0.5 * a * (-a / j + np.sqrt((a / j) ** 2 + 4.0 * d / a))  # reached
    vp = np.where(vp1 <= a * a / j, vp1, vp2)
    t = np.where(cruise, d / v + ta_v, 2.0 * t_acc(vp))
    return t.max(axis=-1)


@dataclass(frozen=True, slots=True, kw_only=True)
class ReachConfig:
    """bin_m: the (radius, height) bin of the table [m]; samples: grid points per sampled
    joint (the joints that move the tool point in the arm's plane, each over its limits);
    local_m: targets this close to the nose are also timed by the local joint step [m];
    max_configs: cap on the tabulated configurations (samples per joint is lowered to keep
    samples ** joints below it)."""

    bin_m: float = 0.01
    samples: int = 32
    local_m: float = 0.08
    max_configs: int = 40000

    def __post_init__(self) -> None:
        if not (math.isfinite(self.bin_m) and self.bin_m > 0):
            raise ConfigError(f"ReachConfig.bin_m must be positive, got {self.bin_m!r}")
        if not (math.isfinite(self.local_m) and self.local_m >= 0):
            raise ConfigError(f"ReachConfig.local_m must be >= 0, got {self.local_m!r}")
        if not (isinstance(self.max_configs, int) and self.max_configs >= 16):
            raise ConfigError(f"ReachConfig.max_configs must be >= 16, got {self.max_configs!r}")
        if not (isinstance(self.samples, int) and self.samples >= 4):
            raise ConfigError(f"ReachConfig.samples must be an integer >= 4, got {self.samples!r}")


_TABLES: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


class ReachMap:
    """The nose's reachable set and joint-space travel times of one arm (module docstring)."""

    def __init__(
        self,
        arm_model: ArmModel,
        limits: MotionLimits | None = None,
        config: ReachConfig | None = None,
        frame: str | int = "nose",
    ) -> None:
        if arm_model.facing_joint is None:
            raise ConfigError(
                "ReachMap needs an arm with a base yaw joint (ArmModel.facing_joint); "
                "plan in the workspace box instead"
            )
        self.arm_model = arm_model
        self.limits = limits or MotionLimits()
        self.config = config or ReachConfig()
        self.frame = frame
        self._yaw = int(arm_model.facing_joint)
        self._axis_xy = np.asarray(arm_model._facing_axis_xy, dtype=np.float64)
        home = arm_model.home_q_rad
        key = (  # the arm's identity: names, limits, home and where the point sits there
            tuple(arm_model.joint_names),
            tuple(arm_model.lower_rad),
            tuple(arm_model.upper_rad),
            tuple(home),
            tuple(arm_model.point(home, frame)),
            str(frame),
            self.config.bin_m,
            self.config.samples,
            self.config.max_configs,
        )
        if key not in _TABLES:
            _TABLES[key] = self._tabulate()
        self._origin, self._table = _TABLES[key]

    def _tabulate(self) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics over the grid of the in-plane joints (the yaw, and joints that
        move the point less than 2 cm per radian at home, held at home): the table origin
        (radius, height) [m] and (n_r, n_z, J) joint vectors per bin, NaN where none."""
        m = self.arm_model
        home = m.home_q_rad.copy()
        J = m.point_jacobian(home, self.frame)
        moving = [i for i in range(len(home)) if i != self._yaw and np.linalg.norm(J[:, i]) > 0.02]
        # at most max_configs configurations: fewer samples per joint on arms with more joints
        n = min(self.config.samples, int(self.config.max_configs ** (1.0 / max(len(moving), 1))))
        axes = [np.linspace(m.lower_rad[i], m.upper_rad[i], max(n, 2)) for i in moving]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(moving))
        offset = m.frame_offset(self.frame)
        pts = np.empty((len(grid), 3))
        q = home.copy()
        for n, row in enumerate(grid):
            q[moving] = row
            M = m._fk(q)
            pts[n] = M.rotation @ offset + M.translation
        # the plane's forward direction at home yaw: points behind the yaw axis are the arm
        # folded back over its base, which the loop's IK does not use
        p0 = m.point(home, self.frame)[:2] - self._axis_xy
        u = p0 / max(float(np.linalg.norm(p0)), 1e-9)
        ahead = (pts[:, :2] - self._axis_xy) @ u
        keep = ahead > 0
        pts, grid = pts[keep], grid[keep]
        rz = np.column_stack([np.linalg.norm(pts[:, :2] - self._axis_xy, axis=1), pts[:, 2]])
        origin = rz.min(axis=0)
        idx = np.floor((rz - origin) / self.config.bin_m).astype(int)
        # per bin the sampled configuration nearest home (the first in cost order)
        order = np.argsort(np.linalg.norm(grid - home[moving], axis=1), kind="stable")
        shape = tuple(idx.max(axis=0) + 1)
        flat = np.ravel_multi_index((idx[order, 0], idx[order, 1]), shape)
        _, first = np.unique(flat, return_index=True)
        table = np.full(shape + (len(home),), np.nan)
        chosen = order[first]
        q_rows = np.tile(home, (len(chosen), 1))
        q_rows[:, moving] = grid[chosen]
        table[idx[chosen, 0], idx[chosen, 1]] = q_rows
        return origin, table

    def solve(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((P,) reachable, (P, J) joint vectors [rad], NaN rows where not) for nose targets
        points_m (P, 3) [m]."""
        m = self.arm_model
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        rel = pts[:, :2] - self._axis_xy
        rz = np.column_stack([np.hypot(rel[:, 0], rel[:, 1]), pts[:, 2]])
        idx = np.floor((rz - self._origin) / self.config.bin_m).astype(int)
        inside = np.all((idx >= 0) & (idx < np.array(self._table.shape[:2])), axis=1)
        q = np.full((len(pts), self._table.shape[2]), np.nan)
        q[inside] = self._table[idx[inside, 0], idx[inside, 1]]
        yaw = self._yaw_of(rel)
        q[:, self._yaw] = yaw
        lo, hi = m.lower_rad[self._yaw], m.upper_rad[self._yaw]
        ok = inside & np.all(np.isfinite(q), axis=1) & (yaw >= lo) & (yaw <= hi)
        q[~ok] = np.nan
        return ok, q

    def _yaw_of(self, rel_xy: np.ndarray) -> np.ndarray:
        """(P,) the facing yaw [rad] of targets at offsets rel_xy (P, 2) [m] from the yaw
        axis (ArmModel.facing_angle, vectorised; it is checked against it in the tests)."""
        m = self.arm_model
        az = np.arctan2(rel_xy[:, 1], rel_xy[:, 0])
        d = az - m._facing_az0
        return m._facing_sign * (d - 2.0 * np.pi * np.round(d / (2.0 * np.pi)))

    def travel_time_s(
        self, q_from_rad: np.ndarray, q_to_rad: np.ndarray, points_m: np.ndarray | None = None
    ) -> np.ndarray:
        """(P,) rest-to-rest time [s] from joints q_from_rad (J,) to each row of q_to_rad
        (P, J) (inf for NaN rows). points_m (P, 3) [m]: the targets those rows reach; then a
        target within local_m of the nose is also timed by the least-norm joint step of the
        point Jacobian at q_from_rad (the table holds one configuration per bin, which may be
        far in joint space from the current one), and the shorter time is taken."""
        q0 = np.asarray(q_from_rad, dtype=np.float64)
        q_to = np.asarray(q_to_rad, dtype=np.float64)
        t = rest_to_rest_time_s(q_to - q0, self.limits)
        ok = np.all(np.isfinite(q_to), axis=-1)
        if points_m is not None:
            m = self.arm_model
            dx = np.asarray(points_m, dtype=np.float64).reshape(-1, 3) - m.point(q0, self.frame)
            near = ok & (np.linalg.norm(dx, axis=1) <= self.config.local_m)
            if np.any(near):
                dq = dx[near] @ np.linalg.pinv(m.point_jacobian(q0, self.frame)).T
                t[near] = np.minimum(t[near], rest_to_rest_time_s(dq, self.limits))
        return np.where(ok, t, np.inf)
