"""Recording a trial: every step to the MCAP log and the rerun recording (each optional)."""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from oio_slam import __version__
from oio_slam.app.loop import StepRecord

#: Attachment of a simulated trial's log: the true fingertip trajectory (TUM text).


def _plain(table: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _plain(v) if isinstance(v, Mapping) else v for k, v in table.items()}


class BeliefSpheres:
    """The last ``size`` range spheres (sensor position (3,) [m], range [m]) the frontend
    reported: what the belief map intersects, drawn as spheres."""

    def __init__(self, size: int = 5) -> None:
        self.size = size
        self._spheres: list[tuple[np.ndarray, float]] = []

    def add(self, centre_m: np.ndarray, radius_m: float) -> None:
        self._spheres = [*self._spheres, (np.asarray(centre_m, dtype=float), float(radius_m))][
            -self.size :
        ]

    def add_observations(self, observations, sensor_positions_m: np.ndarray) -> None:
        """One sphere per observation of a known sensor (sensor_positions_m (S, 3))."""
        for o in observations:
            if 0 <= o.sensor_id < len(sensor_positions_m):
                self.add(sensor_positions_m[o.sensor_id], o.range_m)

    def __bool__(self) -> bool:
        return bool(self._spheres)

    @property
    def centres_m(self) -> np.ndarray:
        return np.array([c for c, _ in self._spheres])

    @property
    def radii_m(self) -> np.ndarray:
        return np.array([r for _, r in self._spheres])


class _PlumeAtWorldTime:
    """The world's plume seen at trial time (the plume clock runs preroll_s ahead)."""

    def __init__(self, world) -> None:
        self._world = world

    def concentration(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        return self._world.plume.concentration(self._world.preroll_s + self._world.t_s, points_m)


class TrialRecorder:
    """Feeds every step of a trial to the MCAP log and the rerun recording (each optional).

    log_path: the MCAP log (its folder must exist: outputs are checked before a trial runs).
    metadata: extra log metadata (e.g. the range calibration used), JSON values. tables: the
    trial file's override tables by name (frontend, estimator, policy, loop, safety, nose:
    :class:`oio_slam.config.TrialConfig`); the attached config holds each non-empty one as a
    table of its name beside the [trial] fields, so that a replay of the log runs the stages
    the trial ran. A simulated trial's log also gets the true fingertip pose of every step
    (/sim/true_pose).
    """

    def __init__(
        self,
        *,
        log_path: Path | None,
        viz_config=None,
        spec=None,
        arm_model=None,
        arm_table: Mapping[str, Any] | None = None,
        metadata: dict[str, Any] | None = None,
        tables: Mapping[str, Mapping[str, Any]] | None = None,
        plume_slice_every_s: float = 5.0,
    ) -> None:
        self.writer = None
        self.viz = None
        self.arm_model = arm_model
        self.world = None
        self._plume_every = plume_slice_every_s
        self._next_slice = 0.0
        self._spheres = BeliefSpheres()
        self._policy = None  # the trial's policy, when it exposes last_decision
        if log_path is not None:
            from oio_slam.io import TrialLogWriter
            from oio_slam.io.records import sanitize

            meta = {"oio_slam_version": __version__, "created_unix_s": f"{time.time():.3f}"}
            if spec is not None:
                meta.update(sanitize(asdict(spec)))
            meta.update(sanitize(dict(metadata or {})))
            # small chunks: a crash (or kill -9) loses at most the open chunk, a few hundred records
            self.writer = TrialLogWriter(log_path, metadata=meta, chunk_size=8 * 1024)
            if spec is not None:
                config = {k: v for k, v in asdict(spec).items() if v is not None}
                if arm_table:
                    config["arm"] = _plain(arm_table)
                for name, table in (tables or {}).items():
                    if table:
                        config[name] = _plain(table)
                self.writer.write_config(config)
        if viz_config is not None and viz_config.enabled:
            from oio_slam.viz import TrialViz

            n_sensors = 2 if arm_model is None else arm_model.n_sensors
            self.viz = TrialViz(viz_config, n_sensors=n_sensors)
            if arm_model is None:
                self.viz.log_arm(None)  # the packaged SO-101 and its joints
            else:
                self.viz.log_arm(arm_model.urdf_path, joint_names=arm_model.joint_names)

    def on_pipeline(self, pipe) -> None:
        """Keep the trial's policy: one with ``last_decision`` (the active seeker) has each
        action's candidates and belief drawn."""
        self._policy = pipe.policy if hasattr(pipe.policy, "last_decision") else None

    def on_world(self, world) -> None:
        self.world = world
        if self.writer is not None:
            self.writer.write_truth(
                world.truth.sources_m,
                {"scenario": world.scenario.name, "plume_model": world.scenario.plume_model},
            )
            urdf = self.arm_model.urdf_path if self.arm_model is not None else None
            default = urdf is None or urdf.name == "so101.urdf"
            self.writer.write_robot("so101" if default or urdf is None else urdf.stem, urdf)
        if self.viz is not None:
            self.viz.log_truth(world.truth.sources_m)

    def on_step(self, r: StepRecord) -> None:
        w = self.writer
        if w is not None:
            w.write_joint_state(r.joint_state)
            for s in r.samples:
                w.write_sensor_sample(s)
            for o in r.observations:
                w.write_observation(o)
            if r.bank is not None:
                w.write_bank(r.bank)
            w.write_command(
                r.t_s,
                world_t_target=r.command.world_t_target,
                joint_target_rad=r.q_target_rad,
                note=r.command.note,
                frame=str(r.command.frame),
                done=r.command.done,
                propose=r.command.propose,
                phase=r.command.phase,
                expected_gain=r.command.expected_gain,
            )
            if self.world is not None and self.arm_model is not None:
                true_q = np.array(self.world.arm.true_q_rad, dtype=float)
                w.write_true_pose(r.joint_state.t_s, self.arm_model.world_T_ee(true_q))
        v = self.viz
        if v is not None and self.arm_model is not None:
            positions = self.arm_model.positions(r.joint_state.q_rad)
            v.log_step(r.k, r.t_s, r.joint_state.q_rad, positions)
            for s in r.samples:
                v.log_sample(s)
            for o in r.observations:
                v.log_observation(o)
            self._spheres.add_observations(r.observations, positions[1:])
            if self._spheres:
                v.log_belief_spheres(r.t_s, self._spheres.centres_m, self._spheres.radii_m, k=r.k)
            if r.bank is not None:
                v.log_bank(r.bank, k=r.k)
            v.log_command(r.t_s, r.command.world_t_target, k=r.k)
            decision = None if self._policy is None else self._policy.last_decision
            if decision is not None and decision.k == r.k:
                v.log_decision(decision)
            if self.world is not None and r.t_s >= self._next_slice:
                z = float(self.world.truth.target_m[2])
                v.log_plume_model_slice(
                    r.t_s,
                    _PlumeAtWorldTime(self.world),
                    z_m=z,
                    x_range_m=(-0.5, 0.5),
                    y_range_m=(-0.5, 0.5),
                    n=32,
                )
                self._next_slice = r.t_s + self._plume_every

    def finish(self, summary: dict) -> None:
        """Write the summary and close the outputs (also after a failed trial: what was
        recorded is kept)."""
        if self.writer is not None:
            try:
                self.writer.write_summary(summary)
            finally:
                self.writer.close()
        if self.viz is not None:
            self.viz.close()
