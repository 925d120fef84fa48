"""Rerun recording of one trial: the arm from its URDF, trajectories, belief map, landmarks.

The only module (with the rest of oio_slam/viz/) that imports rerun.

Entity layout (world = robot base frame = URDF ``base_link``, z up, metres):

- /world/arm/...                 SO-101 from its URDF (meshes), static
- /world/arm/joints/<joint>      per-step joint transforms (named frames, from rerun.urdf)
- /world/fingertip, /world/sensors        current fingertip and sensor points
- /world/trajectory/<part>/<block>        fingertip / sensor paths, one strip per block
- /world/targets                 the controller's target point
- /world/belief/spheres          range spheres of the belief map
- /world/belief/grid             the active seeker's grid belief per action: the cells holding
                                 most of its mass, coloured by their probability
- /world/decision/candidates     the candidate nose targets of an action, coloured by score
                                 (plasma: bright is best; grey: excluded)
- /world/decision/chosen         the target chosen, labelled with the phase and expected gain
- /world/landmarks               candidate landmarks: covariance ellipsoids + rank labels
- /world/truth                   the true source(s), static (simulated trials)
- /world/plume/slice             coloured concentration slice (simulated trials)
- /signals/raw/s<i>, /signals/filtered/s<i>, /signals/rssi/s<i>, /signals/bout/s<i>
- /landmarks/sigma/j<j>          sqrt(largest eigenvalue) of each landmark's covariance
- /decision/gain                 expected gain of each action [nats/s]
- /decision/log                  one text line per action: step, phase, gain, candidates

Timelines: ``trial_time`` (duration, seconds since trial start) and ``step`` (sequence k).
rerun's automatic ``log_time`` / ``log_tick`` timelines are turned off, and the blueprint
opens the viewer on ``trial_time``.
Per-sample data (scalars, joint transforms, points) are buffered and sent with
``send_columns`` every `batch_steps` steps and on flush()/close(): logging a scalar one by one
costs ~40 us, a column row ~0.35 us.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from oio_slam.errors import ConfigError, ModelError, PlumeError
from oio_slam.kinematics.model import so101_urdf_path
from oio_slam.types import LandmarkBank, Observation, SensorSample
from oio_slam.viz.geometry import (
    DEFAULT_ELLIPSOID_PROB,
    chi2_scale,
    concentration_colors,
    ellipsoids_from_covariances,
    mass_colors,
    plane_grid,
    rank_colors,
    score_colors,
    sensor_color,
)

if TYPE_CHECKING:
    from oio_slam.control.active import Decision

logger = logging.getLogger(__name__)

LiveMode = Literal["none", "spawn", "connect", "serve"]
_LIVE_MODES = ("none", "spawn", "connect", "serve")


@contextlib.contextmanager
def _ros_package_path(share_dir: Path | None) -> Iterator[None]:
    """Let rerun's URDF loader resolve package:// mesh URIs (restores the variable after)."""
    if share_dir is None:
        yield
        return
    old = os.environ.get("ROS_PACKAGE_PATH")
    os.environ["ROS_PACKAGE_PATH"] = str(share_dir) + ("" if not old else os.pathsep + old)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("ROS_PACKAGE_PATH", None)
        else:
            os.environ["ROS_PACKAGE_PATH"] = old


@contextlib.contextmanager
def _urdf_for_viewing(path: Path, collision: bool) -> Iterator[Path]:
    """The URDF to hand rerun's loader: `path` itself with collision meshes, else a
    temporary copy without <collision> elements (relative mesh paths made absolute, so the
    copy finds the same files)."""
    if collision:
        yield path
        return
    try:
        tree = ET.parse(path)
    except (ET.ParseError, OSError) as e:
        raise ModelError(f"URDF {path} does not parse: {e}") from e
    for link in tree.getroot().iter("link"):
        for c in link.findall("collision"):
            link.remove(c)
    for mesh in tree.getroot().iter("mesh"):
        name = mesh.get("filename", "")
        if name and "://" not in name and not Path(name).is_absolute():
            mesh.set("filename", str((path.parent / name).resolve()))
    with tempfile.TemporaryDirectory(prefix="oio_urdf_") as d:
        copy = Path(d) / path.name
        tree.write(copy, encoding="utf-8", xml_declaration=True)
        yield copy


@dataclass(frozen=True, slots=True, kw_only=True)
class VizConfig:
    """Where a trial's rerun recording goes and how it is drawn.

    rrd_path: save to this .rrd file (open later with `rerun FILE.rrd`).
    live: "none", "spawn" (start a local viewer), "connect" (a running viewer at `url`),
        "serve" (host gRPC + a web viewer). Combines with rrd_path.
    memory: keep the recording in memory (tests); TrialViz.memory holds it.
    batch_steps: steps buffered before per-sample data is sent as columns (>= 1).
    ellipsoid_prob: probability mass inside each landmark ellipsoid (chi-square, 3 dof).
    urdf_meshes: load the arm's visual meshes (about 9.6 MB in the .rrd for the SO-101)
        rather than frames only.
    collision_meshes: also load the URDF's collision meshes (as much again; off by default:
        the viewer shows the visual ones).
    """

    rrd_path: str | None = None
    live: LiveMode = "none"
    url: str | None = None
    memory: bool = False
    app_id: str = "oio_slam"
    batch_steps: int = 50
    ellipsoid_prob: float = DEFAULT_ELLIPSOID_PROB
    urdf_meshes: bool = True
    collision_meshes: bool = False

    def __post_init__(self) -> None:
        if self.live not in _LIVE_MODES:
            raise ConfigError(f"viz live mode {self.live!r} unknown: use one of {_LIVE_MODES}")
        if self.live != "connect" and self.url is not None:
            raise ConfigError("--url only makes sense with --connect")
        if self.batch_steps < 1:
            raise ConfigError(f"batch_steps must be >= 1, got {self.batch_steps}")
        if not (0.0 < self.ellipsoid_prob < 1.0):
            raise ConfigError(f"ellipsoid_prob must be in (0, 1), got {self.ellipsoid_prob}")
        if not self.app_id:
            raise ConfigError("app_id must not be empty")

    @property
    def enabled(self) -> bool:
        return self.rrd_path is not None or self.live != "none" or self.memory

    @classmethod
    def from_args(cls, args: argparse.Namespace, **overrides: Any) -> VizConfig:
        """Build from the flags add_rerun_args() added."""
        live: LiveMode = "none"
        if getattr(args, "serve", False):
            live = "serve"
        elif getattr(args, "connect", False):
            live = "connect"
        elif getattr(args, "spawn", False):
            live = "spawn"
        rrd = getattr(args, "rrd", None)
        return cls(
            rrd_path=None if rrd is None else str(rrd),
            live=live,
            url=getattr(args, "url", None),
            **overrides,
        )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VizConfig:
        """From a TOML table (keys as the fields); unknown keys are a ConfigError."""
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"unknown viz config keys {sorted(unknown)}")
        return cls(**d)


def add_rerun_args(parser: argparse.ArgumentParser) -> None:
    """Add the rerun flags to a subcommand's parser.

    --rrd PATH (alias --save, as in rerun's scripts) saves a recording; --spawn opens a local
    viewer; --connect [--url URL] streams to a running one; --serve hosts a web viewer;
    --headless is accepted for compatibility and means no viewer (the default).
    """
    g = parser.add_argument_group("visualisation (rerun)")
    g.add_argument(
        "--rrd",
        "--save",
        dest="rrd",
        metavar="PATH",
        default=None,
        help="write a rerun recording (.rrd) of the trial",
    )
    live = g.add_mutually_exclusive_group()
    live.add_argument(
        "--spawn", action="store_true", help="open a local rerun viewer and stream to it"
    )
    live.add_argument(
        "--connect", action="store_true", help="stream to a running rerun viewer (see --url)"
    )
    live.add_argument("--serve", action="store_true", help="host a gRPC server and a web viewer")
    live.add_argument("--headless", action="store_true", help="no viewer (the default)")
    g.add_argument(
        "--url", default=None, help="rerun viewer URL for --connect (default: rerun's local one)"
    )


def default_blueprint(n_sensors: int = 2) -> rrb.Blueprint:
    """3-D world on the left; raw / filtered+RSSI / bout / landmark-sigma series on the right."""
    del n_sensors  # every sensor appears in the same panels, one line each
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="world (robot base frame)"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/signals/raw", name="raw sensor signal"),
                rrb.TimeSeriesView(origin="/signals/filtered", name="filtered (compensated) value"),
                rrb.TimeSeriesView(origin="/signals/rssi", name="olfactory RSSI"),
                rrb.TimeSeriesView(origin="/signals/bout", name="bouts"),
                rrb.TimeSeriesView(origin="/landmarks/sigma", name="landmark sigma [m]"),
                rrb.TimeSeriesView(origin="/decision/gain", name="expected gain [nats/s]"),
                rrb.TextLogView(origin="/decision/log", name="decisions"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="trial_time", state="collapsed"),
        collapse_panels=True,
    )


class TrialViz:
    """One trial's rerun recording. Every method is a cheap no-op when the config is disabled.

    Typical use from the loop:

        viz = TrialViz(VizConfig(rrd_path="trial.rrd"))
        viz.log_arm(joint_names=arm.joint_names)
        viz.log_truth(plume.sources_m)
        for each step k: viz.log_step(k, t_s, q_rad, arm.positions(q_rad)); viz.log_bank(bank, k)
        viz.close()
    """

    def __init__(
        self, config: VizConfig, *, recording_id: str | None = None, n_sensors: int = 2
    ) -> None:
        self.config = config
        self.enabled = config.enabled
        self.k_ellipsoid = chi2_scale(config.ellipsoid_prob, 3)
        self.memory: Any = None
        self._joints: dict[str, Any] = {}
        self._joint_names: tuple[str, ...] = ()
        self._scalars: dict[str, tuple[list[float], list[float]]] = defaultdict(lambda: ([], []))
        self._steps: list[tuple[int, float, np.ndarray | None, np.ndarray | None]] = []
        self._banks: list[tuple[float, int | None, LandmarkBank]] = []
        self._targets: list[tuple[float, int | None, np.ndarray]] = []
        self._decisions: list[Decision] = []
        self._traj_tail: np.ndarray | None = None
        self._block = 0
        self._styled: set[str] = set()
        self._closed = False
        self.rec: rr.RecordingStream | None = None
        if not self.enabled:
            return
        self.rec = rr.RecordingStream(config.app_id, recording_id=recording_id)
        # every record carries trial_time (and step): the wall-clock log_time would be an
        # extra, empty-looking timeline the viewer might open on
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        bp = default_blueprint(n_sensors)
        sinks: list[Any] = []
        if config.rrd_path is not None:
            parent = Path(config.rrd_path).parent
            if not parent.is_dir():
                raise ConfigError(f"cannot write {config.rrd_path}: folder {parent} does not exist")
            sinks.append(rr.FileSink(str(config.rrd_path)))
        if config.live == "spawn":
            rr.spawn(connect=False, recording=self.rec)
            sinks.append(rr.GrpcSink())
        elif config.live == "connect":
            sinks.append(rr.GrpcSink(config.url) if config.url else rr.GrpcSink())
        if config.memory:
            if sinks or config.live == "serve":
                raise ConfigError("memory recording cannot be combined with other sinks")
            self.memory = self.rec.memory_recording()
            self.rec.send_blueprint(bp)
        elif config.live == "serve":
            if sinks:
                raise ConfigError("--serve cannot be combined with --rrd in this version; pick one")
            url = self.rec.serve_grpc(default_blueprint=bp)
            rr.serve_web_viewer(connect_to=url, open_browser=False)
            logger.info("rerun web viewer serving %s", url)
        else:
            self.rec.set_sinks(*sinks, default_blueprint=bp)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        # the URDF's root frame is the world (robot base) frame
        self.rec.log(
            "world/arm/mount",
            rr.Transform3D(parent_frame="tf#/world", child_frame="base_link"),
            static=True,
        )
        self.rec.log(
            "world/legend",
            rr.TextDocument(
                f"Landmark ellipsoids: k = {self.k_ellipsoid:.3f} sigma "
                f"(chi-square, 3 dof, {100 * config.ellipsoid_prob:.0f} % mass). "
                "Colours by rank: red best, orange 2nd, yellow 3rd, blue 4th, grey others."
            ),
            static=True,
        )

    # ------------------------------------------------------------ lifecycle

    def __enter__(self) -> TrialViz:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Send everything buffered and close the sinks. Idempotent."""
        if self._closed:
            return
        self.flush()
        self._closed = True
        if self.rec is not None:
            self.rec.flush()
            if self.memory is None:
                self.rec.disconnect()

    def flush(self) -> None:
        """Send the buffered per-sample data as columns."""
        if self.rec is None or self._closed:
            return
        self._flush_steps()
        self._flush_banks()
        self._flush_targets()
        self._flush_decisions()
        for path, (ts, vs) in self._scalars.items():
            if ts:
                self.rec.send_columns(
                    path,
                    indexes=[rr.TimeColumn("trial_time", duration=np.asarray(ts))],
                    columns=rr.Scalars.columns(scalars=np.asarray(vs, dtype=np.float64)),
                )
                ts.clear()
                vs.clear()

    def _at(self, t_s: float, k: int | None = None) -> None:
        if self.rec is None:
            return
        self.rec.reset_time()
        self.rec.set_time("trial_time", duration=float(t_s))
        if k is not None:
            self.rec.set_time("step", sequence=int(k))

    # ------------------------------------------------------------ the arm

    def log_arm(
        self,
        urdf_path: str | os.PathLike[str] | None = None,
        joint_names: tuple[str, ...] = (
            "shoulder_pan",
            "shoulder_lift",
            "elbow_flex",
            "wrist_flex",
            "wrist_roll",
        ),
    ) -> None:
        """Log the arm model once (static) with rerun's URDF loader, and prepare per-joint
        transforms for `joint_names` (the order of q_rad in log_step). Default: SO-101."""
        if self.rec is None:
            return
        from rerun.urdf import UrdfTree

        path = Path(urdf_path) if urdf_path is not None else so101_urdf_path()
        if not path.is_file():
            raise ModelError(f"URDF {path} not found")
        share = None
        if self.config.urdf_meshes and "cmeel.prefix/share" in path.as_posix():
            share = Path(path.as_posix().split("cmeel.prefix/share")[0]) / "cmeel.prefix/share"
        if self.config.urdf_meshes:
            collision = self.config.collision_meshes
            with _ros_package_path(share), _urdf_for_viewing(path, collision) as shown:
                shown_tree = UrdfTree.from_file_path(shown, entity_path_prefix="world/arm")
                shown_tree.log_to_recording(self.rec)
        tree = UrdfTree.from_file_path(path)
        joints = {j.name: j for j in tree.joints()}
        missing = [n for n in joint_names if n not in joints]
        if missing:
            raise ModelError(f"URDF {path.name} has no joints {missing}; it has {sorted(joints)}")
        self._joints = {n: joints[n] for n in joint_names}
        self._joint_names = tuple(joint_names)
        if not self.config.urdf_meshes:  # still show the frames of the chain
            for j in tree.joints():
                if j.joint_type == "fixed":
                    self.rec.log(
                        f"world/arm/joints/{j.name}", j.compute_transform(0.0), static=True
                    )

    def log_step(
        self,
        k: int,
        t_s: float,
        q_rad: np.ndarray | None = None,
        positions_m: np.ndarray | None = None,
    ) -> None:
        """One step: joint angles q_rad (J,) [rad] (arm.joint_names order) and tool points
        positions_m (1 + S, 3) [m] (fingertip then sensors, as ArmModel.positions gives).
        Buffered; sent every batch_steps steps."""
        if self.rec is None:
            return
        q = None if q_rad is None else np.asarray(q_rad, dtype=np.float64).ravel()
        if q is not None and self._joints and len(q) != len(self._joint_names):
            raise ConfigError(
                f"q_rad has {len(q)} values, the arm has {len(self._joint_names)} joints"
            )
        p = (
            None
            if positions_m is None
            else np.asarray(positions_m, dtype=np.float64).reshape(-1, 3)
        )
        self._steps.append((int(k), float(t_s), q, p))
        if len(self._steps) >= self.config.batch_steps:
            self._flush_steps()

    def _flush_steps(self) -> None:
        if self.rec is None or not self._steps:
            return
        ks = np.array([s[0] for s in self._steps], dtype=np.int64)
        ts = np.array([s[1] for s in self._steps], dtype=np.float64)
        qs = [s[2] for s in self._steps]
        if self._joints and all(q is not None for q in qs):
            Q = np.vstack(qs)  # type: ignore[arg-type]
            idx = [rr.TimeColumn("trial_time", duration=ts), rr.TimeColumn("step", sequence=ks)]
            for i, name in enumerate(self._joint_names):
                cols = self._joints[name].compute_transform_columns(Q[:, i].tolist(), clamp=False)
                self.rec.send_columns(f"world/arm/joints/{name}", indexes=idx, columns=cols)
        ps = [s[3] for s in self._steps]
        if all(p is not None for p in ps):
            P = np.stack(cast(list[np.ndarray], ps))  # (N, 1 + S, 3)
            n, m, _ = P.shape
            idx = [rr.TimeColumn("trial_time", duration=ts), rr.TimeColumn("step", sequence=ks)]
            if "world/fingertip" not in self._styled:
                self.rec.log(
                    "world/fingertip",
                    rr.Points3D.from_fields(radii=0.006, colors=[[60, 200, 120]]),
                    static=True,
                )
                self.rec.log(
                    "world/sensors",
                    rr.Points3D.from_fields(radii=0.005, colors=[[90, 140, 255]]),
                    static=True,
                )
                self._styled.add("world/fingertip")
            self.rec.send_columns(
                "world/fingertip",
                indexes=idx,
                columns=rr.Points3D.columns(positions=P[:, 0, :]),
            )
            if m > 1:
                self.rec.send_columns(
                    "world/sensors",
                    indexes=idx,
                    columns=rr.Points3D.columns(positions=P[:, 1:, :].reshape(-1, 3)).partition(
                        [m - 1] * n
                    ),
                )
            strips = P if self._traj_tail is None else np.concatenate([self._traj_tail[None], P])
            self._at(ts[-1], int(ks[-1]))
            names = ["fingertip"] + [f"sensor_{i}" for i in range(m - 1)]
            for i, name in enumerate(names):
                self.rec.log(
                    f"world/trajectory/{name}/{self._block:05d}",
                    rr.LineStrips3D(
                        [strips[:, i, :]],
                        radii=0.002 if i == 0 else 0.001,
                        colors=[[60, 200, 120]] if i == 0 else [[120, 120, 220]],
                    ),
                )
            self._traj_tail = P[-1]
            self._block += 1
        elif self._steps:
            logger.debug("some steps had no positions: trajectory block skipped")
        self._steps.clear()

    # ------------------------------------------------------------ signals

    def _scalar(
        self,
        path: str,
        t_s: float,
        value: float,
        name: str | None = None,
        color: tuple[int, int, int] | None = None,
    ) -> None:
        if path not in self._styled and self.rec is not None:
            label = name or path.rsplit("/", 1)[-1]
            style = rr.SeriesLines(names=label, colors=None if color is None else [color])
            self.rec.log(path, style, static=True)
            self._styled.add(path)
        ts, vs = self._scalars[path]
        ts.append(float(t_s))
        vs.append(float(value))

    def log_sample(self, sample: SensorSample) -> None:
        """Raw sensor value (V_RL [V] or current [A]) on /signals/raw/s<i>."""
        if self.rec is None:
            return
        self._scalar(
            f"/signals/raw/s{sample.sensor_id}",
            sample.t_s,
            sample.value,
            f"{sample.kind} s{sample.sensor_id}",
            sensor_color(sample.sensor_id),
        )

    def log_observation(self, obs: Observation) -> None:
        """Filtered value, RSSI and bout flag of one observation."""
        if self.rec is None:
            return
        i = obs.sensor_id
        c = sensor_color(i)
        self._scalar(f"/signals/filtered/s{i}", obs.t_s, obs.value, color=c)
        if math.isfinite(obs.rssi):
            self._scalar(f"/signals/rssi/s{i}", obs.t_s, obs.rssi, color=c)
        self._scalar(f"/signals/bout/s{i}", obs.t_s, 1.0 if obs.bout else 0.0, color=c)

    def log_scalar(self, path: str, t_s: float, value: float) -> None:
        """Any other time series (e.g. '/signals/temperature/s0'); buffered like the rest."""
        if self.rec is None:
            return
        self._scalar(path if path.startswith("/") else "/" + path, t_s, value)

    # ------------------------------------------------------------ beliefs and world

    def log_bank(self, bank: LandmarkBank, k: int | None = None) -> None:
        """Every candidate landmark: ellipsoid (k-sigma), centre, rank label; and its sigma.

        Buffered like the per-step data and sent as columns (one row per bank, partitioned
        by its number of landmarks); an empty bank shows no landmark at its time."""
        if self.rec is None:
            return
        self._banks.append((float(bank.t_s), None if k is None else int(k), bank))
        if len(self._banks) >= self.config.batch_steps:
            self._flush_banks()

    def _flush_banks(self) -> None:
        if self.rec is None or not self._banks:
            return
        banks, self._banks = self._banks, []
        ts = np.array([b[0] for b in banks])
        idx = [rr.TimeColumn("trial_time", duration=ts)]
        if all(b[1] is not None for b in banks):
            idx.append(
                rr.TimeColumn("step", sequence=np.array([b[1] for b in banks], dtype=np.int64))
            )
        lengths = [len(b[2].landmarks) for b in banks]
        lms = [lm for b in banks for lm in b[2].landmarks]
        if lms:
            halves, quats, sigmas = ellipsoids_from_covariances(
                np.array([lm.covariance_m2 for lm in lms], dtype=np.float64), self.k_ellipsoid
            )
            centers = np.array([lm.position_m for lm in lms], dtype=np.float64).reshape(-1, 3)
            colors = rank_colors(np.array([lm.rank for lm in lms]))
            labels = [
                f"#{lm.rank} j{lm.j} " + (f"σ={sg * 100:.1f} cm" if math.isfinite(sg) else "σ=?")
                for lm, sg in zip(lms, sigmas, strict=True)
            ]
            row_t = np.repeat(ts, lengths)
            for lm, t, sg in zip(lms, row_t, sigmas, strict=True):
                if math.isfinite(sg):
                    self._scalar(f"/landmarks/sigma/j{lm.j}", float(t), float(sg))
        else:
            halves = centers = np.zeros((0, 3))
            quats = np.zeros((0, 4))
            colors = np.zeros((0, 4), dtype=np.uint8)
            labels = []
        if "world/landmarks" not in self._styled:
            self.rec.log(
                "world/landmarks",
                rr.Ellipsoids3D.from_fields(fill_mode="MajorWireframe"),
                static=True,
            )
            self._styled.add("world/landmarks")
        self.rec.send_columns(
            "world/landmarks",
            indexes=idx,
            columns=rr.Ellipsoids3D.columns(
                centers=centers, half_sizes=halves, quaternions=quats, colors=colors, labels=labels
            ).partition(lengths),
        )
        self.rec.send_columns(
            "world/landmarks/centers",
            indexes=idx,
            columns=rr.Points3D.columns(positions=centers, colors=colors).partition(lengths),
        )

    def log_belief_spheres(
        self, t_s: float, centers_m: np.ndarray, radii_m: np.ndarray, k: int | None = None
    ) -> None:
        """Range spheres of the belief map: centres (M, 3) [m], radii (M,) [m]."""
        if self.rec is None:
            return
        c = np.asarray(centers_m, dtype=np.float64).reshape(-1, 3)
        r = np.asarray(radii_m, dtype=np.float64).ravel()
        if len(c) != len(r):
            raise ConfigError(f"{len(c)} sphere centres but {len(r)} radii")
        self._at(t_s, k)
        self.rec.log(
            "world/belief/spheres",
            rr.Ellipsoids3D(
                centers=c,
                half_sizes=np.repeat(r[:, None], 3, axis=1),
                colors=[[120, 180, 255, 90]],
                fill_mode="MajorWireframe",
            ),
        )

    def log_command(self, t_s: float, world_t_target: np.ndarray, k: int | None = None) -> None:
        """The controller's target point (3,) [m]; buffered, sent with the steps."""
        if self.rec is None:
            return
        p = np.asarray(world_t_target, dtype=np.float64).reshape(3)
        self._targets.append((float(t_s), None if k is None else int(k), p))
        if len(self._targets) >= self.config.batch_steps:
            self._flush_targets()

    def _flush_targets(self) -> None:
        if self.rec is None or not self._targets:
            return
        rows, self._targets = self._targets, []
        idx = [rr.TimeColumn("trial_time", duration=np.array([r[0] for r in rows]))]
        if all(r[1] is not None for r in rows):
            idx.append(
                rr.TimeColumn("step", sequence=np.array([r[1] for r in rows], dtype=np.int64))
            )
        if "world/targets" not in self._styled:
            self.rec.log(
                "world/targets",
                rr.Points3D.from_fields(radii=0.006, colors=[[255, 255, 255]]),
                static=True,
            )
            self._styled.add("world/targets")
        self.rec.send_columns(
            "world/targets",
            indexes=idx,
            columns=rr.Points3D.columns(positions=np.array([r[2] for r in rows])),
        )

    def log_decision(self, decision: Decision) -> None:
        """One action of the active seeker (:class:`oio_slam.control.active.Decision`): its
        grid belief, its candidates coloured by score, the chosen target, the phase and the
        expected gain, at the decision's trial_time and step. Buffered like the steps."""
        if self.rec is None:
            return
        self._decisions.append(decision)
        g = decision.expected_gain
        if g is not None and math.isfinite(g):
            self._scalar("/decision/gain", decision.t_s, g, "expected gain")
        if len(self._decisions) >= self.config.batch_steps:
            self._flush_decisions()

    def _flush_decisions(self) -> None:
        if self.rec is None or not self._decisions:
            return
        rows, self._decisions = self._decisions, []
        idx = [
            rr.TimeColumn("trial_time", duration=np.array([d.t_s for d in rows])),
            rr.TimeColumn("step", sequence=np.array([d.k for d in rows], dtype=np.int64)),
        ]
        if "world/decision" not in self._styled:
            self.rec.log("world/belief/grid", rr.Points3D.from_fields(radii=0.005), static=True)
            self.rec.log(
                "world/decision/candidates", rr.Points3D.from_fields(radii=0.004), static=True
            )
            self.rec.log(
                "world/decision/chosen",
                rr.Points3D.from_fields(radii=0.009, colors=[[0, 255, 200]], show_labels=True),
                static=True,
            )
            self._styled.add("world/decision")

        rec = self.rec

        def send_points(entity: str, points: list[np.ndarray], colors: list[np.ndarray]) -> None:
            # one batch of points per row, sent as one partitioned column
            rec.send_columns(
                entity,
                indexes=idx,
                columns=rr.Points3D.columns(
                    positions=np.concatenate([p.reshape(-1, 3) for p in points]),
                    colors=np.concatenate([c.reshape(-1, 4) for c in colors]),
                ).partition([len(p) for p in points]),
            )

        send_points(
            "world/belief/grid",
            [d.belief_cells_m for d in rows],
            [mass_colors(d.belief_mass) for d in rows],
        )
        send_points(
            "world/decision/candidates",
            [d.candidates_m for d in rows],
            [score_colors(d.scores) for d in rows],
        )
        labels = [_decision_label(d) for d in rows]
        self.rec.send_columns(
            "world/decision/chosen",
            indexes=idx,
            columns=rr.Points3D.columns(
                positions=np.array([d.target_m for d in rows], dtype=np.float64).reshape(-1, 3),
                labels=labels,
            ),
        )
        self.rec.send_columns(
            "decision/log",
            indexes=idx,
            columns=rr.TextLog.columns(
                text=[
                    f"step {d.k}: {lab}, {len(d.candidates_m)} candidates"
                    + ("" if d.chosen_index is None else f", chose #{d.chosen_index}")
                    + f", belief: {len(d.belief_mass)} cells hold "
                    + f"{100 * float(np.sum(d.belief_mass)):.0f} %"
                    for d, lab in zip(rows, labels, strict=True)
                ],
                level=["INFO"] * len(rows),
            ),
        )

    def log_truth(self, sources_m: np.ndarray) -> None:
        """True source positions (K, 3) [m], static."""
        if self.rec is None:
            return
        s = np.asarray(sources_m, dtype=np.float64).reshape(-1, 3)
        self.rec.log(
            "world/truth",
            rr.Points3D(
                s,
                radii=0.012,
                colors=[[255, 0, 255]],
                labels=[f"true source {i}" for i in range(len(s))],
            ),
            static=True,
        )

    def log_plume_slice(
        self,
        t_s: float,
        points_m: np.ndarray,
        concentration_ppm: np.ndarray,
        vmax_ppm: float | None = None,
    ) -> None:
        """A plume concentration slice: points (N, 3) [m] coloured by concentration (N,) [ppm]."""
        if self.rec is None:
            return
        p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        c = np.asarray(concentration_ppm, dtype=np.float64).ravel()
        if len(p) != len(c):
            raise ConfigError(f"{len(p)} points but {len(c)} concentrations")
        self._at(t_s)
        self.rec.log(
            "world/plume/slice",
            rr.Points3D(p, radii=0.004, colors=concentration_colors(c, vmax_ppm)),
        )

    def log_plume_model_slice(
        self,
        t_s: float,
        plume: Any,
        *,
        z_m: float,
        x_range_m: tuple[float, float] = (-0.1, 0.5),
        y_range_m: tuple[float, float] = (-0.4, 0.4),
        n: int = 40,
        vmax_ppm: float | None = None,
    ) -> None:
        """Sample a PlumeModel (ARCHITECTURE section 4) on an n x n horizontal grid at height
        z_m [m] and time t_s, and draw it with log_plume_slice. Call it at the trial's current
        time only (a stateful plume advances to t_s)."""
        if self.rec is None:
            return
        pts = plane_grid(x_range_m, y_range_m, z_m, n)
        try:
            c = np.asarray(plume.concentration(float(t_s), pts), dtype=np.float64)
        except Exception as e:  # noqa: BLE001 - any plume failure becomes our error
            raise PlumeError(f"plume model failed on the viz slice at t={t_s:.3f} s: {e}") from e
        if c.shape != (len(pts),):
            raise PlumeError(
                f"plume returned shape {c.shape} for {len(pts)} points; expected ({len(pts)},)"
            )
        self.log_plume_slice(t_s, pts, c, vmax_ppm)


def _decision_label(d: Decision) -> str:
    """The phase and the expected gain of a decision, for its chosen point and its log line."""
    g = d.expected_gain
    gain = "" if g is None else (f" {g:.4f} nats/s" if math.isfinite(g) else f" {g}")
    return f"{d.phase}{gain}"
