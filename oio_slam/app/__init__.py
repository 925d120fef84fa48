"""Command implementations behind oio_slam.cli (run, replay, train, hw scan, log).

This is the I/O layer: it opens files and ports, prints, and wires the algorithm packages
together. The algorithms themselves (frontend, estimation, control) do no I/O.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from oio_slam import __version__
from oio_slam.control.loop import StepRecord
from oio_slam.errors import ConfigError, LogError

logger = logging.getLogger(__name__)


# ---- trial recording: MCAP log and rerun recording, both optional -----------------------------
class TrialRecorder:
    """Feeds every step of a trial to the MCAP log and the rerun recording (each optional)."""

    def __init__(self, *, log_path: Path | None, viz_config=None, spec=None, arm_model=None,
                 plume_slice_every_s: float = 5.0) -> None:
        self.writer = None
        self.viz = None
        self.arm_model = arm_model
        self.world = None
        self._plume_every = plume_slice_every_s
        self._next_slice = 0.0
        self._spheres: list[tuple[np.ndarray, float]] = []
        if log_path is not None:
            from oio_slam.io import TrialLogWriter

            log_path.parent.mkdir(parents=True, exist_ok=True)
            meta = {"oio_slam_version": __version__, "created_unix_s": f"{time.time():.3f}"}
            if spec is not None:
                meta.update({k: str(v) for k, v in asdict(spec).items()})
            # small chunks: a crash (or kill -9) loses at most the open chunk, a few hundred records
            self.writer = TrialLogWriter(log_path, metadata=meta, chunk_size=8 * 1024)
            if spec is not None:
                self.writer.write_config({k: v for k, v in asdict(spec).items() if v is not None})
        if viz_config is not None and viz_config.enabled:
            from oio_slam.viz import TrialViz

            self.viz = TrialViz(viz_config, n_sensors=2 if arm_model is None else arm_model.n_sensors)
            self.viz.log_arm(None if arm_model is None else arm_model.urdf_path,
                             joint_names=None if arm_model is None else arm_model.joint_names)

    def on_world(self, world) -> None:
        self.world = world
        if self.writer is not None:
            self.writer.write_truth(world.truth.sources_m, {"scenario": world.scenario.name,
                                                            "plume_model": world.scenario.plume_model})
            self.writer.write_robot("so101", self.arm_model.urdf_path if self.arm_model is not None else None)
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
            w.write_command(r.t_s, world_t_target=r.command.world_t_target, joint_target_rad=r.q_target_rad,
                            note=r.command.note, frame=str(r.command.frame), done=r.command.done)
        v = self.viz
        if v is not None and self.arm_model is not None:
            positions = self.arm_model.positions(r.joint_state.q_rad)
            v.log_step(r.k, r.t_s, r.joint_state.q_rad, positions)
            for s in r.samples:
                v.log_sample(s)
            for o in r.observations:
                v.log_observation(o)
                if 0 <= o.sensor_id < len(positions) - 1:
                    self._spheres = (self._spheres + [(positions[1 + o.sensor_id], o.range_m)])[-5:]
            if self._spheres:
                v.log_belief_spheres(r.t_s, np.array([c for c, _ in self._spheres]),
                                     np.array([rr for _, rr in self._spheres]), k=r.k)
            if r.bank is not None:
                v.log_bank(r.bank, k=r.k)
            v.log_command(r.t_s, r.command.world_t_target, k=r.k)
            if self.world is not None and r.t_s >= self._next_slice:
                z = float(self.world.truth.target_m[2])
                v.log_plume_model_slice(r.t_s, _PlumeAtWorldTime(self.world), z_m=z,
                                        x_range_m=(-0.5, 0.5), y_range_m=(-0.5, 0.5), n=32)
                self._next_slice = r.t_s + self._plume_every

    def finish(self, summary: dict) -> None:
        if self.writer is not None:
            self.writer.write_summary(summary)
            self.writer.close()
        if self.viz is not None:
            self.viz.close()


class _PlumeAtWorldTime:
    """The world's plume seen at trial time (the plume clock runs preroll_s ahead)."""

    def __init__(self, world) -> None:
        self._world = world

    def concentration(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        return self._world.plume.concentration(self._world.preroll_s + self._world.t_s, points_m)


def _progress_bar(total_s: float, desc: str):
    from tqdm import tqdm

    bar = tqdm(total=round(total_s, 1), desc=desc, unit="sim s", disable=None, leave=False,
               bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}]")

    def update(t_s: float) -> None:
        bar.n = min(round(t_s, 1), bar.total)
        bar.refresh()
    return bar, update


def format_summary(s: dict) -> str:
    def f(v, unit="", spec=".2f"):
        return "-" if v is None else f"{v:{spec}}{unit}"
    lines = [
        f"oio-slam run: {s['algo']} / {s['sensor']} / seed {s['seed']}",
        f"  ended              {s.get('reason', '')}",
        f"  first pass         {f(s['time_to_localize_s'], ' s', '.1f')}   (oracle {f(s['oracle_time_s'], ' s', '.1f')}, limit {s['time_limit_s']:.0f} s)",
        ("  declaration        no declaration" if not s.get("declared") else
         f"  declaration        {'SUCCESS' if s['declared_success'] else 'WRONG'} at "
         f"{f(s['declared_s'], ' s', '.1f')}, error {f(s['declared_error_m'], ' m', '.3f')}, "
         f"sigma {f(s['declared_sigma_m'], ' m', '.3f')}"),
        f"  final distance     {f(s['final_distance_m'], ' m', '.3f')}   (success radius {s['success_radius_m']:.2f} m)",
        f"  best landmark      error {f(s['landmark_error_m'], ' m', '.3f')}, sigma {f(s['landmark_sigma_m'], ' m', '.3f')}",
        f"  steps              {s['n_steps']} in {s['wall_s']:.2f} s wall",
    ]
    return "\n".join(lines)


# ---- run --------------------------------------------------------------------------------------
def run_command(args) -> dict:
    from oio_slam.trial import TrialSpec, run_sim_trial
    from oio_slam.viz import VizConfig

    if bool(args.arm) != bool(args.nose):
        raise ConfigError("hardware runs need both --arm URL and --nose URL")
    spec = TrialSpec(algo=args.algo, sensor=args.sensor, seed=args.seed,
                     scenario=None if args.scenario is None else str(args.scenario), plume=args.plume,
                     rl_model=None if args.rl_model is None else str(args.rl_model), time_limit_s=args.time_limit,
                     sensor_lag_steps=args.sensor_lag_steps, success_radius_m=args.success_radius)
    if args.scenario is not None and not Path(args.scenario).is_file():
        from oio_slam.sim.scenario import builtin_scenarios

        if str(args.scenario) not in builtin_scenarios():
            raise ConfigError(f"scenario {args.scenario} not found: give a TOML path or one of {builtin_scenarios()}")
    viz_cfg = VizConfig.from_args(args, app_id="oio_slam_run")
    if args.arm:
        return run_hardware(args, spec, viz_cfg)
    from oio_slam.kinematics import ArmModel

    recorder = TrialRecorder(log_path=args.log, viz_config=viz_cfg, spec=spec, arm_model=ArmModel.default())
    limit = spec.time_limit_s or 60.0
    bar, update = _progress_bar(limit, f"{spec.algo}/{spec.sensor} seed {spec.seed}")
    summary = None
    try:
        summary = run_sim_trial(spec, on_step=recorder.on_step, on_world=recorder.on_world, progress=update)
    finally:
        bar.close()
        recorder.finish(summary or {"aborted": True})
    out = sys.stderr if str(args.json) == "-" else sys.stdout
    print(format_summary(summary), file=out)
    return summary


class WallClock:
    """Real time since construction (the Clock protocol for hardware runs)."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep_until(self, t_s: float) -> None:
        dt = t_s - self.now()
        if dt > 0:
            time.sleep(dt)


def run_hardware(args, spec, viz_cfg) -> dict:
    """The same loop on a real arm and sensor board. No ground truth: the trial ends when the
    policy declares the source found or at the time limit."""
    from oio_slam.control.loop import LoopConfig, run_trial
    from oio_slam.estimation import make_estimator
    from oio_slam.frontend import Frontend
    from oio_slam.hardware.factory import open_arm, open_nose
    from oio_slam.kinematics import ArmModel
    from oio_slam.trial import ESTIMATOR_POLICIES, estimator_config, frontend_config, make_policy, summary_dict

    arm_model = ArmModel.default()
    clock = WallClock()
    recorder = TrialRecorder(log_path=args.log, viz_config=viz_cfg, spec=spec, arm_model=arm_model)
    w = recorder.writer

    def on_raw(t_host_s: float, data: bytes) -> None:
        if w is not None:
            w.write_raw("board", data, t_s=t_host_s)

    arm = nose = None
    completed = False
    try:
        arm = open_arm(args.arm, calibration=args.calibration, clock=clock.now,
                       config={"dry_run": bool(getattr(args, "dry_run", False))})
        nose = open_nose(args.nose, clock=clock.now, on_raw=on_raw)
        fe_cfg = frontend_config(spec.sensor)
        frontend = Frontend(fe_cfg)
        estimator = (make_estimator(spec.algo, estimator_config(arm_model, fe_cfg.rssi))
                     if spec.algo in ESTIMATOR_POLICIES else None)
        policy = make_policy(spec, arm_model, fe_cfg.rssi)
        limit = spec.time_limit_s or 60.0
        outcome = run_trial(arm=arm, nose=nose, clock=clock, arm_model=arm_model,
                            observe=lambda s: frontend.feed_many(s) + frontend.flush(), policy=policy,
                            estimator=estimator,
                            config=LoopConfig(time_limit_s=limit, sensor_lag_steps=spec.sensor_lag_steps),
                            rng=np.random.default_rng(spec.seed), truth=None, on_step=recorder.on_step)
        summary = summary_dict(spec, outcome, time_limit_s=limit, success_radius_m=0.10, oracle_s=None)
        completed = True
    finally:
        if nose is not None:
            nose.close()
        if arm is not None:
            arm.close()  # torque off
        if not completed and w is not None:
            w.close()  # Ctrl-C or a lost device: what was logged so far stays readable
    recorder.finish(summary)
    print(format_summary(summary), file=sys.stderr if str(args.json) == "-" else sys.stdout)
    return summary


# ---- replay -----------------------------------------------------------------------------------
def replay_steps(reader):
    """Group a log's raw records into the loop's steps: (JointState, [SensorSample, ...]).

    The loop logs each step's joint state first, then the sensor samples it consumed."""
    from oio_slam.types import JointState, SensorSample

    steps: list[tuple[JointState, list[SensorSample]]] = []
    for entry in reader.records():
        rec = entry.value
        if isinstance(rec, JointState):
            steps.append((rec, []))
        elif isinstance(rec, SensorSample) and steps:
            steps[-1][1].append(rec)
    return steps


def replay(reader, estimator_name: str, *, on_step=None):
    """Run the logged raw data through the same frontend and a fresh estimator; returns
    (estimator, [(t_s, world_T_ee), ...], [LandmarkBank per step])."""
    from oio_slam.estimation import make_estimator
    from oio_slam.frontend import Frontend
    from oio_slam.kinematics import ArmModel
    from oio_slam.control.loop import StepBuilder
    from oio_slam.trial import estimator_config, frontend_config

    cfg = reader.config or {}
    sensor = cfg.get("sensor", "mox")
    arm_model = ArmModel.default()
    fe_cfg = frontend_config(sensor, cfg.get("scenario"))
    frontend = Frontend(fe_cfg)
    est = make_estimator(estimator_name, estimator_config(arm_model, fe_cfg.rssi))
    traj, banks = [], []
    steps = replay_steps(reader)
    if not steps:
        raise LogError("the log holds no joint states: nothing to replay")
    builder = StepBuilder(arm_model, int(cfg.get("sensor_lag_steps", 0)))
    for k, (js, samples) in enumerate(steps):
        obs = tuple(frontend.feed_many(samples) + frontend.flush())
        step = builder.add(js, obs)
        if step is not None:
            est.add_step(step)
            traj.append((step.t_s, step.world_T_ee))
        if estimator_name != "batch":
            banks.append(est.bank())
        if on_step is not None:
            on_step(k, js, samples, obs)
    return est, traj, banks


def replay_command(args) -> dict:
    from oio_slam.io import TrialLogReader

    t0 = time.perf_counter()
    reader = TrialLogReader(args.log)
    if reader.status is not None and getattr(reader.status, "truncated", False):
        logger.warning("%s is truncated; replaying what could be read", args.log)
    est, traj, banks = replay(reader, args.estimator)
    bank = est.bank()
    out = {
        "estimator": args.estimator,
        "landmarks": [{"position_m": [float(x) for x in lm.position_m], "sigma_m": float(lm.sigma_m), "rank": int(lm.rank)}
                      for lm in bank.landmarks],
        "landmark_error_m": None,
        "n_poses": len(traj),
        "wall_s": 0.0,
    }
    best = bank.best()
    if reader.has_truth and best is not None:
        out["landmark_error_m"] = float(np.linalg.norm(best.position_m - reader.truth.sources_m[0]))
    online = list(reader.banks())
    if online and online[-1].best() is not None and best is not None:
        out["online_best_position_m"] = [float(x) for x in online[-1].best().position_m]
        out["difference_from_online_m"] = float(np.linalg.norm(best.position_m - online[-1].best().position_m))
    if args.tum is not None:
        from oio_slam.io.tum import write_tum

        write_tum(args.tum, np.array([t for t, _ in traj]), [p for _, p in traj])
    if getattr(args, "rrd", None) is not None:
        from oio_slam.viz import log_trial_to_rrd

        log_trial_to_rrd(args.log, args.rrd)
    out["wall_s"] = time.perf_counter() - t0
    lines = [f"replay {args.log} with {args.estimator}: {out['n_poses']} poses, {len(bank.landmarks)} landmarks"]
    if best is not None:
        lines.append(f"  best landmark at {np.round(best.position_m, 3).tolist()} m, sigma {best.sigma_m:.3f} m"
                     + ("" if out["landmark_error_m"] is None else f", error {out['landmark_error_m']:.3f} m"))
    if "difference_from_online_m" in out:
        lines.append(f"  differs from the online estimate by {out['difference_from_online_m']:.4f} m")
    print("\n".join(lines), file=sys.stderr if str(args.json) == "-" else sys.stdout)
    return out


# ---- train, hardware, logs ----------------------------------------------------------------------
def train_command(args) -> int:
    from oio_slam.control import train as train_mod

    return train_mod.run(args)


def log_command(args) -> int:
    if args.log_command == "recover":
        from oio_slam.io.commands import cmd_recover

        return cmd_recover(args.src, args.dst)
    from oio_slam.io import describe_log

    print(describe_log(args.log))
    return 0
