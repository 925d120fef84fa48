"""``oio-slam run``: one trial on the simulator or on hardware, recorded and summarised."""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from oio_slam.config import TrialConfig
from oio_slam.errors import ConfigError, EStopError

if TYPE_CHECKING:
    from oio_slam.hardware.estop import EStop, EStopMode
    from oio_slam.viz.trial_viz import LiveMode

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True, kw_only=True)
class Outputs:
    """Where a run writes. json: the summary ('-' for stdout); log: the MCAP trial log; rrd:
    the rerun recording; live: rerun viewer mode (none, spawn, connect, serve) and its url;
    collision_meshes: the recording also draws the URDF's collision meshes (the ones the
    safety checks use)."""

    json: Path | None = None
    log: Path | None = None
    rrd: Path | None = None
    live: str = "none"
    url: str | None = None
    collision_meshes: bool = False

    def files(self) -> list[Path]:
        return [p for p in (self.json, self.log, self.rrd) if p is not None and str(p) != "-"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Hardware:
    """A real rig: arm and sensor-board URLs, the LeRobot arm calibration, dry run."""

    arm: str | None
    nose: str | None
    calibration: Path | None = None
    #: torque stays off and goals are not sent: the run reads and logs only
    dry_run: bool = False

    def __post_init__(self) -> None:
        if not (self.arm and self.nose):
            raise ConfigError("hardware runs need both --arm URL and --nose URL")


def prepare_outputs(paths: Iterable[Path]) -> None:
    """One rule for every output file, checked before any work: its folder is created when
    missing; a path that is a folder, or a folder that cannot be created or written, is a
    ConfigError naming it."""
    for p in paths:
        if p.is_dir():
            raise ConfigError(f"output {p} is a folder: give a file path")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ConfigError(f"cannot create the folder of output {p}: {e.strerror}") from e
        if not os.access(p.parent, os.W_OK):
            raise ConfigError(f"cannot write output {p}: {p.parent} is not writable")


def write_json(obj: dict, dest: Path | None) -> None:
    """obj as JSON at dest ('-': stdout; None: nowhere)."""
    if dest is None:
        return
    text = json.dumps(obj, indent=2, allow_nan=False)
    if str(dest) == "-":
        sys.stdout.write(text + "\n")
    else:
        dest.write_text(text + "\n")


def _progress_bar(total_s: float, desc: str):
    from tqdm import tqdm

    bar = tqdm(
        total=round(total_s, 1),
        desc=desc,
        unit="sim s",
        disable=None,
        leave=False,
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}]",
    )

    def update(t_s: float) -> None:
        bar.n = min(round(t_s, 1), bar.total)
        bar.refresh()

    return bar, update


def format_summary(s: dict) -> str:
    """The summary as a few lines for a terminal."""

    def f(v, unit="", spec=".2f"):
        return "-" if v is None else f"{v:{spec}}{unit}"

    if not s.get("declared"):
        declaration = "no declaration"
    else:
        declaration = (
            f"{'SUCCESS' if s['declared_success'] else 'WRONG'} at "
            f"{f(s['declared_s'], ' s', '.1f')}, error {f(s['declared_error_m'], ' m', '.3f')}, "
            f"sigma {f(s['declared_sigma_m'], ' m', '.3f')}"
        )
    limit = f(s["time_limit_s"], " s", ".0f")
    extra = []
    if s.get("task") == "map":
        n_map = len(s.get("map") or [])
        extra.append(
            f"  map                OSPA {f(s.get('ospa_m'), ' m', '.3f')}, {n_map} landmark(s), "
            f"cardinality error {f(s.get('cardinality_error'), '', 'd')}"
        )
    if s.get("safety_refusals"):
        extra.append(f"  safety refusals    {s['safety_refusals']} target(s) refused")
    return "\n".join(
        [
            f"oio-slam run: {s['algo']} / {s['sensor']} / seed {s['seed']}",
            f"  ended              {s.get('reason', '')}",
            f"  first pass         {f(s['time_to_localize_s'], ' s', '.1f')}   "
            f"(oracle {f(s['oracle_time_s'], ' s', '.1f')}, limit {limit})",
            f"  declaration        {declaration}",
            f"  final distance     {f(s['final_distance_m'], ' m', '.3f')}   "
            f"(success radius {f(s['success_radius_m'], ' m')})",
            f"  best landmark      error {f(s['landmark_error_m'], ' m', '.3f')}, "
            f"sigma {f(s['landmark_sigma_m'], ' m', '.3f')}   "
            f"(first landmark at {f(s.get('first_landmark_s'), ' s', '.1f')})",
            *extra,
            f"  steps              {s['n_steps']} in {s['wall_s']:.2f} s wall",
        ]
    )


def _check_scenario(config: TrialConfig) -> None:
    scenario = config.trial.scenario
    if scenario is None or Path(scenario).is_file():
        return
    from oio_slam.sim.scenario import builtin_scenarios

    if scenario not in builtin_scenarios():
        raise ConfigError(
            f"scenario {scenario} not found: give a TOML path or one of {builtin_scenarios()}"
        )


def _viz_config(outputs: Outputs):
    if outputs.rrd is None and outputs.live == "none":
        return None
    from oio_slam.viz import VizConfig

    return VizConfig(
        rrd_path=None if outputs.rrd is None else str(outputs.rrd),
        live=cast("LiveMode", outputs.live),  # VizConfig checks it
        url=outputs.url,
        collision_meshes=outputs.collision_meshes,
        app_id="oio_slam_run",
    )


def run(
    config: TrialConfig,
    outputs: Outputs,
    hardware: Hardware | None = None,
    *,
    estop: EStopMode = "auto",
) -> dict:
    """Run one trial (simulated, or on hardware), record it, print and write its summary.

    Outputs are checked before the trial starts. A world error (e.g. a plume returning NaN,
    at pre-roll or mid-trial) is raised after the partial log is closed.

    estop: the software emergency stop on stdin (see oio_slam.hardware.estop): "auto" watches
    a terminal (q or space), "stdin" also a pipe (a line), "off" nothing. A stop ends the run
    as Ctrl-C does (torque off, board stopped, log closed), then raises EStopError.
    """
    from oio_slam.app.pipeline import range_calibration_name
    from oio_slam.hardware.estop import EStop

    _check_scenario(config)
    prepare_outputs(outputs.files())
    spec = config.trial
    calib = range_calibration_name(spec.sensor, spec.scenario, spec.range_calibration)
    viz_cfg = _viz_config(outputs)
    stop = EStop(estop)
    try:
        try:
            stop.start()
            if stop.active:
                print(f"oio-slam run: emergency stop armed: {stop.hint}", file=sys.stderr)
            if hardware is not None:
                summary = run_hardware(config, hardware, outputs, viz_cfg, calib, stop)
            else:
                summary = run_simulated(config, outputs, viz_cfg, calib, stop)
        finally:
            stop.stop()
    except KeyboardInterrupt:
        if stop.triggered is None:
            raise
        raise EStopError(_estop_message(stop, outputs, hardware)) from None
    out = sys.stderr if str(outputs.json) == "-" else sys.stdout
    print(format_summary(summary), file=out)
    write_json(summary, outputs.json)
    return summary


def _estop_message(stop: EStop, outputs: Outputs, hardware: Hardware | None) -> str:
    after = stop.triggered_after_s or 0.0
    what = (
        "the arm's torque is off (support the arm) and the sensor board is stopped"
        if hardware is not None
        else "the simulated trial was abandoned"
    )
    log = ""
    if outputs.log is not None and outputs.log.is_file():
        log = f"; the trial log {outputs.log} is closed and readable"
    return (
        f"emergency stop ({stop.triggered} {after:.1f} s into the run): {what}{log}; "
        "no summary was written"
    )


def _aborted(stop: EStop | None, e: BaseException | None = None) -> dict:
    """The log's summary of a run that did not finish."""
    if stop is not None and stop.triggered is not None:
        return {"aborted": True, "reason": f"emergency stop ({stop.triggered})"}
    if e is None:
        return {"aborted": True}
    return {"aborted": True, "reason": f"{type(e).__name__}: {e}"}


def run_simulated(
    config: TrialConfig, outputs: Outputs, viz_cfg, calib: str | None, stop: EStop | None = None
) -> dict:
    from oio_slam.app.pipeline import build_arm_model
    from oio_slam.app.recorder import TrialRecorder
    from oio_slam.app.trial import sim_trial, trial_scenario

    spec = config.trial
    arm_model = build_arm_model(config)
    recorder = TrialRecorder(
        log_path=outputs.log,
        viz_config=viz_cfg,
        spec=spec,
        arm_model=arm_model,
        arm_table=config.arm,
        metadata={"range_calibration": calib},
        tables=config.stage_tables(),
    )
    bar = None
    try:  # from here on, whatever stops the run (Ctrl-C too), the log keeps what was recorded
        limit = (
            trial_scenario(spec).protocol.time_limit_s
            if spec.time_limit_s is None
            else spec.time_limit_s
        )
        bar, show = _progress_bar(limit, f"{spec.algo}/{spec.sensor} seed {spec.seed}")

        def update(t_s: float) -> None:
            show(t_s)
            if stop is not None:
                stop.check()  # once per action, as the hardware clock's sleeps do

        from tqdm.contrib.logging import logging_redirect_tqdm

        with logging_redirect_tqdm():  # log lines print above the bar, not through it
            summary = sim_trial(
                config,
                on_step=recorder.on_step,
                on_world=recorder.on_world,
                on_pipeline=recorder.on_pipeline,
                progress=update,
                arm_model=arm_model,
            ).to_dict()
    except BaseException as e:
        if bar is not None:
            bar.close()
        recorder.finish(_aborted(stop, e))
        raise
    bar.close()
    recorder.finish(summary)
    return summary


class WallClock:
    """Real time since construction (the Clock protocol for hardware runs). stop: an
    emergency stop its sleeps wait on (they raise as the stop's SIGINT does, see
    EStop.check)."""

    def __init__(self, stop: EStop | None = None) -> None:
        self._t0 = time.monotonic()
        self._stop = stop

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep_until(self, t_s: float) -> None:
        dt = t_s - self.now()
        if self._stop is not None:
            self._stop.wait(dt)
        elif dt > 0:
            time.sleep(dt)


def run_hardware(
    config: TrialConfig,
    hardware: Hardware,
    outputs: Outputs,
    viz_cfg,
    calib: str | None,
    stop: EStop | None = None,
) -> dict:
    """The same loop on a real arm and sensor board, with the same pipeline as a simulated
    trial. Scored when the source position is given (TrialSpec.source_at), from forward
    kinematics of the encoders; otherwise the trial ends when the policy declares the source
    found or at the time limit, unscored."""
    from oio_slam.app.loop import LoopConfig, Truth, run_trial
    from oio_slam.app.pipeline import build_arm_model, build_pipeline
    from oio_slam.app.recorder import TrialRecorder
    from oio_slam.app.trial import guarded_arm, safety_checker, safety_refusals, trial_summary
    from oio_slam.config import override
    from oio_slam.hardware.factory import open_arm, open_nose

    if config.nose:
        raise ConfigError(
            "the [nose] table configures the simulated nose; on hardware the sensor board "
            "decides which sensors it reads: remove the table for a hardware trial"
        )
    spec = config.trial
    arm_model = build_arm_model(config)
    recorder = TrialRecorder(
        log_path=outputs.log,
        viz_config=viz_cfg,
        spec=spec,
        arm_model=arm_model,
        arm_table=config.arm,
        metadata={"range_calibration": calib},
        tables=config.stage_tables(),
    )
    w = recorder.writer

    def on_raw(t_host_s: float, data: bytes) -> None:
        if w is not None:
            w.write_raw("board", data, t_s=t_host_s)

    pipe = build_pipeline(config, arm_model)
    assert pipe.policy is not None  # built unless with_policy=False
    recorder.on_pipeline(pipe)
    limit = spec.time_limit_s or LoopConfig().time_limit_s
    radius = spec.success_radius_m or LoopConfig().success_radius_m
    loop_cfg = LoopConfig(
        time_limit_s=limit, success_radius_m=radius, sensor_lag_steps=spec.sensor_lag_steps
    )
    if config.loop:
        loop_cfg = override(loop_cfg, config.loop, "loop")
    arm = nose = None
    summary = None
    try:
        # Hardware checks that both URLs are given
        assert hardware.arm is not None and hardware.nose is not None
        source = None if spec.source_at is None else np.asarray(spec.source_at, dtype=float)
        # the vial stands at --source-at, if given; the slow part of the set-up (collision
        # meshes) comes before the trial clock starts, so that it does not eat into the time
        # limit while the devices are already open
        checker = safety_checker(arm_model, config, vials_m=source)
        clock = WallClock(stop)
        arm = open_arm(
            hardware.arm,
            calibration=hardware.calibration,
            clock=clock.now,
            config={"dry_run": hardware.dry_run},
        )
        nose = open_nose(hardware.nose, clock=clock.now, on_raw=on_raw)
        truth = None
        if source is not None:
            truth = Truth(source, lambda: arm_model.positions(arm.read().q_rad)[1:])
        guarded = guarded_arm(arm, checker)  # every target checked before it is sent
        outcome = run_trial(
            arm=guarded,
            nose=nose,
            clock=clock,
            arm_model=arm_model,
            observe=pipe.observe,
            policy=pipe.policy,
            estimator=pipe.estimator,
            config=loop_cfg,
            rng=np.random.default_rng(spec.seed),
            truth=truth,
            on_step=recorder.on_step,
        )
        extra = {
            "frontend_dropped": int(pipe.frontend.stats.dropped),
            "ik_unreached": int(outcome.counters.get("ik_unreached", 0)),
            "safety_refusals": safety_refusals(guarded),
            "source_m": None if spec.source_at is None else [float(x) for x in spec.source_at],
            "range_calibration": pipe.range_calibration,
        }
        summary = trial_summary(
            spec,
            outcome,
            time_limit_s=loop_cfg.time_limit_s,
            success_radius_m=loop_cfg.success_radius_m,
            oracle_s=None,
            extra=extra,
            sources_m=None if truth is None else truth.all_sources(),
        ).to_dict()
    finally:
        if nose is not None:
            nose.close()
        if arm is not None:
            arm.close()  # torque off
        # also after Ctrl-C or a lost device: what was logged so far stays readable
        recorder.finish(summary or _aborted(stop))
    return summary
