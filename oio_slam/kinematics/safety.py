"""Safety checks of commanded joint targets, and the Arm wrapper that applies them.

:class:`SafetyChecker` decides whether a joint target (and the straight joint path to it from
where the arm is) is safe to send: every joint origin, the fingertip and each sensor inside
the workspace box; no moving link nor sensor board below the table top; no two non-adjacent
links of the URDF's collision meshes touching; no link or board inside a declared vial.
Collision geometry comes from the URDF (``pin.buildGeomFromUrdf`` with COLLISION geometry,
reduced like the arm model: locked joints stay at their angles) and is tested with coal
(hpp-fcl), which Pinocchio ships with. The sensor boards, which the URDF does not describe,
are capsules from the fingertip frame to each sensor.

Pairs excluded from the self-collision test: links on the same joint or on adjacent joints
(parent and child), and pairs that already touch at the arm model's home configuration
(meshes that meet by design, such as a servo horn in its bracket; each is logged at DEBUG).
Links fixed to the base are not tested against the table they stand on.

:class:`GuardedArm` wraps any :class:`~oio_slam.devices.Arm`: each ``command`` is checked
first, and a refused target is never sent, nor clipped into something else: the arm is told
to hold where it last read, the refusal is counted (``refusals``) and logged.

Limits (what the checker does not know): the path between two targets is taken as the straight
line in joint space (what a time-synchronised trajectory from rest follows; a target changed
in mid-motion bends the real path a little); the vial is an upright cylinder; the checks use
the URDF's joint limits, not the servos' calibrated ranges.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

try:  # Pinocchio 3.x ships hpp-fcl, 4.x its successor coal (same shapes, same names)
    import coal
except ImportError:  # pragma: no cover - depends on the installed Pinocchio
    import hppfcl as coal

from oio_slam.config import SafetyConfig
from oio_slam.devices import Arm
from oio_slam.errors import ConfigError, ModelError
from oio_slam.kinematics.model import ArmModel
from oio_slam.types import JointState

logger = logging.getLogger(__name__)

__all__ = ["GuardedArm", "SafetyChecker", "SafetyVerdict"]

#: Side of the slab that stands for the table (and everything below it) [m].
_TABLE_SIZE_M = 4.0
#: A refusal is logged at WARNING this many times per arm, then at DEBUG (all are counted).
_WARN_REFUSALS = 5


@dataclass(frozen=True, slots=True)
class SafetyVerdict:
    """ok: the target may be sent. reason: why not ('' when ok). q_rad: (J,) the
    configuration that failed [rad] (the target or a point on the path to it; None when ok)."""

    ok: bool
    reason: str = ""
    q_rad: np.ndarray | None = None


def _package_dirs(urdf: Path) -> list[str]:
    """Folders a ``package://`` mesh URI of this URDF may resolve against (its ancestors)."""
    return [str(p) for p in list(urdf.resolve().parents)[:6]]


def _segment_placement(a: np.ndarray, b: np.ndarray) -> pin.SE3:
    """The frame of a capsule (axis z, centred) that spans a -> b (3,) [m]."""
    d = b - a
    n = float(np.linalg.norm(d))
    z = d / n
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z])
    return pin.SE3(R, 0.5 * (a + b))


@functools.lru_cache(maxsize=4)
def _arm_geometry(
    urdf: str, lock_joint_ids: tuple[int, ...], q_ref: tuple[float, ...]
) -> tuple[pin.Model, pin.GeometryModel]:
    """The URDF's model and collision meshes, locked joints fixed at q_ref (the full model's
    configuration). Loading the meshes and building their bounding-volume trees is the slow
    part (about 1.5 s for the SO-101 on an idle machine): done once per process and URDF."""
    path = Path(urdf)
    full = pin.buildModelFromUrdf(urdf)
    try:
        geom = pin.buildGeomFromUrdf(
            full, urdf, pin.GeometryType.COLLISION, package_dirs=_package_dirs(path)
        )
    except (ValueError, RuntimeError) as e:
        raise ModelError(
            f"could not load the collision meshes of {path}: {e}; check that the mesh files "
            "it names exist, or set [safety] enabled = false"
        ) from e
    if not lock_joint_ids:
        return full, geom
    model, geoms = pin.buildReducedModel(full, [geom], list(lock_joint_ids), np.array(q_ref))
    return model, geoms[0]


class SafetyChecker:
    """Checks joint targets of ``arm_model``'s arm against ``config`` (see the module doc).

    vials_m: (V, 3) declared vial tops in the world frame [m], used when ``config.vials_m`` is
    None (a simulated world's sources, or a hardware trial's --source-at). Building loads the
    URDF's collision meshes (about 0.1 s for the SO-101); a check costs a few hundred
    microseconds per configuration (benchmarks/bench_kinematics.py measures it).
    """

    def __init__(
        self,
        arm_model: ArmModel,
        config: SafetyConfig | None = None,
        *,
        vials_m: np.ndarray | None = None,
    ) -> None:
        self.arm_model = arm_model
        self.config = config or SafetyConfig()
        cfg = self.config
        vials = cfg.vials_m if cfg.vials_m is not None else vials_m
        self.vials_m = np.asarray(vials if vials is not None else [], dtype=float).reshape(-1, 3)
        if not np.all(np.isfinite(self.vials_m)):
            raise ConfigError(f"vial positions must be finite, got {self.vials_m.tolist()}")
        self._lo = np.asarray(cfg.workspace_min_m, dtype=float)
        self._hi = np.asarray(cfg.workspace_max_m, dtype=float)
        self.model, self.geom = self._build_geometry()
        self.data = self.model.createData()
        self.geom_data = pin.GeometryData(self.geom)
        self.n_checks = 0
        self._ee_frame = self.model.getFrameId(arm_model.ee_frame)

    # ---- construction ------------------------------------------------------------------------
    def _build_geometry(self) -> tuple[pin.Model, pin.GeometryModel]:
        m = self.arm_model
        urdf = m.urdf_path
        model, meshes = _arm_geometry(
            str(urdf), m.lock_joint_ids, tuple(float(x) for x in m.q_ref_full)
        )
        if model.nq != m.n_joints:
            raise ModelError(f"the collision model of {urdf.name} does not match the arm model")
        geom = meshes.copy()  # shares the meshes; the obstacles below are this checker's own
        if geom.ngeoms == 0:
            logger.warning(
                "%s has no collision geometry: the self-collision check covers the sensor "
                "boards only",
                urdf.name,
            )
        links = list(range(geom.ngeoms))
        tools = self._add_tool(model, geom)
        table = self._add_table(geom)
        vials = self._add_vials(geom)
        self._add_pairs(model, geom, links, tools, table, vials)
        return model, geom

    def _add_tool(self, model: pin.Model, geom: pin.GeometryModel) -> list[int]:
        r = self.config.tool_radius_m
        if r <= 0:
            return []
        frame = model.frames[model.getFrameId(self.arm_model.ee_frame)]
        out = []
        for i, s in enumerate(np.asarray(self.arm_model.tool.ee_t_sensor_m, dtype=float)):
            length = float(np.linalg.norm(s))
            if length < 1e-6:
                continue
            placement = frame.placement * _segment_placement(np.zeros(3), s)
            obj = pin.GeometryObject(
                f"sensor_board_{i}", frame.parentJoint, placement, coal.Capsule(r, length)
            )
            out.append(geom.addGeometryObject(obj))
        return out

    def _add_table(self, geom: pin.GeometryModel) -> int | None:
        if not self.config.table:
            return None
        z = self.config.table_z_m
        # a slab whose top is the table top (+ margin): coal tests a box against a mesh by its
        # bounding volumes, a half-space against every triangle (1000x slower, measured)
        top = float(z) + self.config.table_margin_m
        slab = coal.Box(_TABLE_SIZE_M, _TABLE_SIZE_M, _TABLE_SIZE_M)
        where = pin.SE3(np.eye(3), np.array([0.0, 0.0, top - 0.5 * _TABLE_SIZE_M]))
        return geom.addGeometryObject(pin.GeometryObject("table", 0, where, slab))

    def _add_vials(self, geom: pin.GeometryModel) -> list[int]:
        out = []
        for v, top in enumerate(self.vials_m):
            bottom = float(self.config.table_z_m)
            height = float(top[2]) - bottom
            if height <= 1e-4:
                logger.warning("vial %d at %s is not above the table: not checked", v, top)
                continue
            centre = np.array([top[0], top[1], bottom + 0.5 * height])
            shape = coal.Cylinder(self.config.vial_radius_m, height)
            obj = pin.GeometryObject(f"vial_{v}", 0, pin.SE3(np.eye(3), centre), shape)
            out.append(geom.addGeometryObject(obj))
        return out

    def _add_pairs(
        self,
        model: pin.Model,
        geom: pin.GeometryModel,
        links: list[int],
        tools: list[int],
        table: int | None,
        vials: list[int],
    ) -> None:
        objs = geom.geometryObjects

        def adjacent(a: int, b: int) -> bool:
            ja, jb = objs[a].parentJoint, objs[b].parentJoint
            return ja == jb or model.parents[ja] == jb or model.parents[jb] == ja

        pairs = []
        if self.config.self_collision:
            arm = links + tools
            pairs += [(a, b) for i, a in enumerate(arm) for b in arm[i + 1 :] if not adjacent(a, b)]
        moving = [g for g in links + tools if objs[g].parentJoint != 0]
        if table is not None:
            pairs += [(g, table) for g in moving]
        pairs += [(g, v) for v in vials for g in moving]
        for a, b in pairs:
            geom.addCollisionPair(pin.CollisionPair(a, b))
        # pairs that touch at home touch by design (or the obstacle sits where the arm rests)
        data, gdata = model.createData(), pin.GeometryData(geom)
        pin.computeCollisions(model, data, geom, gdata, self.arm_model.home_q_rad, False)
        for k in reversed(range(len(geom.collisionPairs))):
            if gdata.collisionResults[k].isCollision():
                cp = geom.collisionPairs[k]
                a, b = objs[cp.first].name, objs[cp.second].name
                if b == "table" or b.startswith("vial_"):
                    logger.warning(
                        "%s touches the %s at the arm's home configuration: not checked "
                        "against it (lower [safety] table_margin_m or move the vial)",
                        a,
                        b,
                    )
                else:
                    logger.debug("%s and %s touch at home: pair not checked", a, b)
                geom.removeCollisionPair(cp)
        self.n_pairs = len(geom.collisionPairs)

    # ---- checks ------------------------------------------------------------------------------
    def check(self, q_rad: np.ndarray) -> SafetyVerdict:
        """Is the configuration q_rad (J,) [rad] (clipped to the joint limits, as the arm
        clips it) safe? Workspace first (cheap), then collisions."""
        m = self.arm_model
        q = np.clip(np.asarray(q_rad, dtype=float), m.lower_rad, m.upper_rad)
        self.n_checks += 1
        if not self.config.enabled:
            return SafetyVerdict(True)
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self._ee_frame)
        M = self.data.oMf[self._ee_frame]
        tool = np.asarray(m.tool.ee_t_sensor_m, dtype=float) @ M.rotation.T + M.translation
        joints = np.array([self.data.oMi[j].translation for j in range(1, self.model.njoints)])
        points = np.vstack([joints, M.translation, tool])
        if self.config.table:
            low = points[:, 2] < self.config.table_z_m + self.config.table_margin_m
            if np.any(low[1:]):  # the first joint (the base's turntable) stands on the table
                p = points[1 + int(np.argmax(low[1:]))]
                return SafetyVerdict(
                    False,
                    f"a point of the arm at {np.round(p, 3).tolist()} m would go below "
                    "the table top (+ margin)",
                    q,
                )
        outside = np.any((points < self._lo) | (points > self._hi), axis=1)
        if np.any(outside):
            p = points[int(np.argmax(outside))]
            return SafetyVerdict(
                False,
                f"a point of the arm at {np.round(p, 3).tolist()} m would leave the workspace "
                f"box {list(self.config.workspace_min_m)}..{list(self.config.workspace_max_m)}",
                q,
            )
        pin.updateGeometryPlacements(self.model, self.data, self.geom, self.geom_data)
        if pin.computeCollisions(self.geom, self.geom_data, True):
            return SafetyVerdict(False, self._collision_reason(), q)
        return SafetyVerdict(True)

    def _collision_reason(self) -> str:
        objs = self.geom.geometryObjects
        for k, res in enumerate(self.geom_data.collisionResults):
            if res.isCollision():
                cp = self.geom.collisionPairs[k]
                a, b = objs[cp.first].name, objs[cp.second].name
                if b == "table":
                    return f"{a} would go below the table top (+ margin)"
                if b.startswith("vial_"):
                    return f"{a} would hit {b.replace('_', ' ')}"
                return f"{a} would hit {b} (self-collision)"
        return "collision"

    def check_move(self, q_from_rad: np.ndarray | None, q_to_rad: np.ndarray) -> SafetyVerdict:
        """Is the target q_to_rad (J,) [rad] safe, and the straight joint path to it from
        q_from_rad (J,) [rad] (None: the target only), sampled every ``path_step_rad``?"""
        target = self.check(q_to_rad)
        step = self.config.path_step_rad
        if not target.ok or q_from_rad is None or step <= 0 or not self.config.enabled:
            return target
        m = self.arm_model
        a = np.clip(np.asarray(q_from_rad, dtype=float), m.lower_rad, m.upper_rad)
        b = np.clip(np.asarray(q_to_rad, dtype=float), m.lower_rad, m.upper_rad)
        n = math.ceil(float(np.max(np.abs(b - a))) / step)
        for i in range(1, n):
            v = self.check(a + (b - a) * (i / n))
            if not v.ok:
                return SafetyVerdict(False, f"on the way to the target: {v.reason}", v.q_rad)
        return target


class GuardedArm:
    """An Arm whose targets are checked before they are sent (see the module doc).

    ``refusals``: targets refused so far; ``last_refusal``: the latest verdict. Everything
    else (reading, closing, the error contract of bad targets) is the wrapped arm's.
    """

    def __init__(self, arm: Arm, checker: SafetyChecker) -> None:
        self.arm = arm
        self.checker = checker
        self.joint_names = arm.joint_names
        self.refusals = 0
        self.last_refusal: SafetyVerdict | None = None
        self._last: JointState | None = None

    def read(self) -> JointState:
        js = self.arm.read()
        self._last = js
        return js

    def command(self, q_target_rad: np.ndarray) -> None:
        q = np.asarray(q_target_rad, dtype=float)
        if q.shape != (len(self.joint_names),) or not np.all(np.isfinite(q)):
            self.arm.command(q)  # the wrapped arm raises its KinematicsError
            return
        here = None if self._last is None else self._last.q_rad
        if here is not None and np.array_equal(q, here):
            self.arm.command(q)  # a hold where the arm is: nothing moves, nothing to check
            return
        verdict = self.checker.check_move(here, q)
        if verdict.ok:
            self.arm.command(q)
            return
        self.refusals += 1
        self.last_refusal = verdict
        level = logging.WARNING if self.refusals <= _WARN_REFUSALS else logging.DEBUG
        logger.log(
            level,
            "safety: target %s rad refused (%s); the arm holds (refusal %d%s)",
            np.round(q, 3).tolist(),
            verdict.reason,
            self.refusals,
            "; further refusals are logged at DEBUG" if self.refusals == _WARN_REFUSALS else "",
        )
        if self._last is None:
            self._last = self.arm.read()
        self.arm.command(self._last.q_rad)

    def close(self) -> None:
        if self.refusals:
            logger.info("safety: %d target(s) refused in this run", self.refusals)
        self.arm.close()
