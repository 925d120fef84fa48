"""``oio-slam replay``: the logged raw data through the same frontend and a fresh estimator.

The stages come from :func:`oio_slam.app.pipeline.build_pipeline` with the log's trial
configuration (sensor, scenario, sensor lag, range calibration), so a replay with the online
estimator reproduces the online estimates exactly. The chosen estimator's own results are
what the outputs show: its landmarks (JSON), its fingertip trajectory (TUM) and its banks
(rerun).
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from oio_slam.errors import ConfigError, LogError, OioSlamError

if TYPE_CHECKING:
    from oio_slam.estimation.batch import BatchEstimator

logger = logging.getLogger(__name__)

ESTIMATORS = ("isam2", "batch", "ekf")


@dataclass(frozen=True, slots=True)
class ReplayResult:
    """What a replay computed. trajectory: (t_s, world_T_ee) per step, the chosen estimator's
    pose estimates (iSAM2: each pose as estimated when it was added; batch: the whole-trial
    solution; EKF: the forward kinematics it conditions on, as it estimates no pose).
    banks: the bank after every logged step (batch: only the final one). n_dropped: joint
    states dropped (NaN or the wrong number of joints)."""

    estimator: Any
    trajectory: list[tuple[float, Any]]
    banks: list[Any]
    n_dropped: int = 0
    steps: list[tuple[Any, list, tuple]] = field(default_factory=list)
    arm_model: Any = None


def replay_steps(reader, n_joints: int | None = None) -> tuple[list[tuple[Any, list]], int]:
    """Group a log's raw records into the loop's steps: (JointState, [SensorSample, ...]).

    The loop logs each step's joint state first, then the sensor samples it consumed. A joint
    state with NaN values or a vector of the wrong length (n_joints) is dropped and counted,
    like an undecodable record; its samples join the previous step. Returns (steps, dropped).
    """
    from oio_slam.types import JointState, SensorSample

    steps: list[tuple[JointState, list[SensorSample]]] = []
    dropped = 0
    for entry in reader.records():
        rec = entry.value
        if isinstance(rec, JointState):
            q = np.asarray(rec.q_rad, dtype=float)
            if (
                (n_joints is not None and q.shape != (n_joints,))
                or not np.all(np.isfinite(q))
                or not math.isfinite(rec.t_s)
            ):
                dropped += 1
                logger.debug("joint state at t=%s dropped: %s", rec.t_s, q)
                continue
            steps.append((rec, []))
        elif isinstance(rec, SensorSample) and steps:
            steps[-1][1].append(rec)
    if dropped:
        logger.warning("%s: dropped %d joint states (NaN or wrong length)", reader.path, dropped)
    return steps, dropped


def log_trial_config(
    reader, *, range_calibration: str | None = None, estimator: str = "isam2", stages=None
):
    """The TrialConfig a log was recorded with (sensor, scenario, lag, calibration, and the
    [frontend] and [estimator] tables the trial ran with, where its attached config holds
    them), for the pipeline that replays it. range_calibration overrides the log's; stages (a
    TrialConfig) overrides each of the two tables that it gives (non-empty)."""
    from oio_slam.config import TrialConfig, TrialSpec

    cfg = reader.config or {}
    calib = range_calibration if range_calibration is not None else cfg.get("range_calibration")
    spec = TrialSpec(
        algo=estimator if estimator != "batch" else "isam2",
        sensor=cfg.get("sensor", "mox"),
        scenario=cfg.get("scenario"),
        sensor_lag_steps=int(cfg.get("sensor_lag_steps", 0)),
        range_calibration=calib,
        urdf=cfg.get("urdf"),
    )
    tables = {}
    for name in ("frontend", "estimator"):
        given = getattr(stages, name, None) if stages is not None else None
        logged = cfg.get(name)
        if given:
            tables[name] = given
        elif isinstance(logged, dict):
            tables[name] = logged
    return TrialConfig(trial=spec, arm=cfg.get("arm", {}), **tables)


def _logged_proposals(reader, n_steps: int) -> list:
    """The landmark proposal logged with each step's command (None where none), one per
    step; all None (logged) when the log's commands do not pair one to one with its steps."""
    commands = reader.commands()
    if len(commands) != n_steps:
        if any(c.propose is not None for c in commands):
            logger.warning(
                "%s: %d commands for %d steps; the logged landmark proposals are not replayed",
                reader.path,
                len(commands),
                n_steps,
            )
        return [None] * n_steps
    return [c.propose for c in commands]


def _pose_estimate(est, k: int):
    """The estimator's current pose estimate of step k, or None when it has none."""
    from oio_slam.estimation.isam2 import X

    values = est.estimate() if hasattr(est, "estimate") else None
    if values is not None and values.exists(X(k)):
        return values.atPose3(X(k))
    return None


def replay(
    reader,
    estimator_name: str,
    *,
    range_calibration: str | None = None,
    stages=None,
    on_step: Callable[..., None] | None = None,
) -> ReplayResult:
    """Run the logged raw data through the pipeline with a fresh estimator (isam2, batch or
    ekf). stages: a TrialConfig whose [frontend] / [estimator] tables apply over the log's.
    on_step(k, js, samples, obs) is called after each step."""
    from oio_slam.app.loop import StepBuilder
    from oio_slam.app.pipeline import build_arm_model, build_pipeline
    from oio_slam.estimation.estimator_base import SeedableEstimator
    from oio_slam.estimation.isam2 import X

    if estimator_name not in ESTIMATORS:
        raise LogError(f"unknown estimator {estimator_name!r}; choose {', '.join(ESTIMATORS)}")
    config = log_trial_config(reader, range_calibration=range_calibration, stages=stages)
    arm_model = build_arm_model(config)
    pipe = build_pipeline(config, arm_model, estimator=estimator_name, with_policy=False)
    est = pipe.estimator
    assert est is not None  # build_pipeline was given an estimator name
    steps, dropped = replay_steps(reader, arm_model.n_joints)
    if not steps:
        raise LogError(f"{reader.path} holds no joint states: nothing to replay")
    builder = StepBuilder(arm_model, config.trial.sensor_lag_steps)
    proposals = _logged_proposals(reader, len(steps))
    traj: list[tuple[float, Any]] = []
    banks = []
    added: list[tuple[int, float, Any]] = []
    for k, (js, samples) in enumerate(steps):
        obs = tuple(pipe.observe(samples))
        step = builder.add(js, obs)
        if step is not None:
            est.add_step(step)
            added.append((step.k, step.t_s, step.world_T_ee))
            if estimator_name == "isam2":
                pose = _pose_estimate(est, step.k)
                traj.append((step.t_s, pose if pose is not None else step.world_T_ee))
        if estimator_name != "batch":
            banks.append(est.bank())
        if proposals[k] is not None and isinstance(est, SeedableEstimator):
            est.propose(proposals[k])  # after the bank, as the loop does
        if on_step is not None:
            on_step(k, js, samples, obs)
    if estimator_name == "batch":
        banks.append(est.bank())
        result = cast("BatchEstimator", est).result
        values = result.values if result is not None else None
        traj = [
            (t, values.atPose3(X(k)) if values is not None and values.exists(X(k)) else pose)
            for k, t, pose in added
        ]
    elif estimator_name == "ekf":
        traj = [(t, pose) for _, t, pose in added]
    return ReplayResult(est, traj, banks, dropped, [(js, s, ()) for js, s in steps], arm_model)


@dataclass(frozen=True, slots=True, kw_only=True)
class ReplayOptions:
    """One replay's choices and outputs (all optional)."""

    estimator: str = "isam2"
    range_calibration: str | None = None
    tum: Path | None = None
    rrd: Path | None = None
    #: the estimator's landmarks over time (CSV: t_s,j,x,y,z,sigma_m,rank)
    landmarks_csv: Path | None = None
    #: a TrialConfig whose [frontend] / [estimator] tables apply
    stages: Any = None


def truth_tum_path(tum: Path) -> Path:
    """Where the ground-truth trajectory goes beside a TUM file: PATH.truth.tum."""
    return tum.with_name(tum.stem + ".truth" + (tum.suffix or ".tum"))


def _write_tum(tum: Path, reader, result: ReplayResult) -> Path | None:
    """The estimator's trajectory at tum and, when the log holds it, the true one beside it
    (returned)."""
    from oio_slam.io.tum import write_trajectory_tum, write_true_trajectory_tum

    write_trajectory_tum(tum, result.trajectory)
    if not reader.true_poses():
        return None
    path = truth_tum_path(tum)
    write_true_trajectory_tum(path, reader)
    return path


def _draw(rrd: Path, reader, result: ReplayResult, estimator: str) -> None:
    """A rerun recording of the replay: the logged arm and signals, the estimator's banks."""
    from oio_slam.viz import TrialViz, VizConfig

    arm = result.arm_model
    with TrialViz(VizConfig(rrd_path=str(rrd), app_id=f"oio_slam_replay_{estimator}")) as viz:
        viz.log_arm(arm.urdf_path, joint_names=arm.joint_names)
        if reader.has_truth:
            viz.log_truth(reader.truth.sources_m)
        n = len(result.steps)
        for k, (js, samples, _) in enumerate(result.steps):
            viz.log_step(k, js.t_s, js.q_rad, arm.positions(js.q_rad))
            for s in samples:
                viz.log_sample(s)
            if len(result.banks) == n:
                viz.log_bank(result.banks[k], k)
        if result.banks and len(result.banks) != n:
            viz.log_bank(result.banks[-1], n - 1)
        viz.flush()


def replay_log(log: Path, options: ReplayOptions) -> dict:
    """Replay one log; the replay JSON object (estimator, landmarks, landmark_error_m,
    n_poses, wall_s, and diagnostics; where the log has ground truth, ospa_m and
    cardinality_error of the replayed bank against every true source, as the mapping task
    scores its map). Writes options.tum / options.rrd when given."""
    from oio_slam.io import TrialLogReader

    t0 = time.perf_counter()
    reader = TrialLogReader(log)
    if reader.status is not None and getattr(reader.status, "truncated", False):
        logger.warning("%s is truncated; replaying what could be read", log)
    res = replay(
        reader,
        options.estimator,
        range_calibration=options.range_calibration,
        stages=options.stages,
    )
    bank = res.banks[-1] if res.banks else res.estimator.bank()
    out: dict[str, Any] = {
        "estimator": options.estimator,
        "landmarks": [
            {
                "position_m": [float(x) for x in lm.position_m],
                "sigma_m": float(lm.sigma_m),
                "rank": int(lm.rank),
            }
            for lm in bank.landmarks
        ],
        "landmark_error_m": None,
        "n_poses": len(res.trajectory),
        "wall_s": 0.0,
    }
    best = bank.best()
    if reader.has_truth and best is not None:
        out["landmark_error_m"] = float(np.linalg.norm(best.position_m - reader.truth.sources_m[0]))
    if reader.has_truth:  # the mapping task's score of the replayed bank, every true source
        from oio_slam.app.trial import map_dict

        scored = map_dict("map", bank, np.asarray(reader.truth.sources_m, dtype=float))
        out["ospa_m"] = scored["ospa_m"]
        out["cardinality_error"] = scored["cardinality_error"]
    online = list(reader.banks())
    online_best = online[-1].best() if online else None
    if online_best is not None and best is not None:
        out["online_best_position_m"] = [float(x) for x in online_best.position_m]
        out["difference_from_online_m"] = float(
            np.linalg.norm(best.position_m - online_best.position_m)
        )
    if res.n_dropped:
        out["dropped_joint_states"] = res.n_dropped
    if options.tum is not None:
        _write_tum(options.tum, reader, res)
    if options.landmarks_csv is not None:
        from oio_slam.io.tum import write_landmarks_csv

        write_landmarks_csv(options.landmarks_csv, res.banks)
    if options.rrd is not None:
        _draw(options.rrd, reader, res, options.estimator)
    out["wall_s"] = time.perf_counter() - t0
    return out


def describe(log: Path, out: dict) -> str:
    """A few lines saying what a replay found."""
    lines = [
        f"replay {log} with {out['estimator']}: {out['n_poses']} poses, "
        f"{len(out['landmarks'])} landmarks"
    ]
    if out["landmarks"]:
        b = out["landmarks"][0]
        err = out["landmark_error_m"]
        lines.append(
            f"  best landmark at {np.round(b['position_m'], 3).tolist()} m, "
            f"sigma {b['sigma_m']:.3f} m" + ("" if err is None else f", error {err:.3f} m")
        )
    if out.get("ospa_m") is not None:
        lines.append(
            f"  map: OSPA {out['ospa_m']:.3f} m, cardinality error {out['cardinality_error']:+d}"
        )
    if "difference_from_online_m" in out:
        lines.append(
            f"  differs from the online estimate by {out['difference_from_online_m']:.4f} m"
        )
    return "\n".join(lines)


def replay_one(log: Path, options: ReplayOptions) -> tuple[dict | None, str | None]:
    """One log of several: (its replay JSON object with "log" first, None), or (None, what
    went wrong) when it cannot be replayed (unreadable, truncated to nothing, or an
    estimator failure), so one bad log never stops the others. Runs in a worker process."""
    try:
        return {"log": str(log), **replay_log(log, options)}, None
    except OioSlamError as e:
        return None, str(e)
    except (RuntimeError, ValueError, OSError, np.linalg.LinAlgError) as e:
        logger.debug("replay of %s failed", log, exc_info=True)
        return None, f"{type(e).__name__}: {e}"


def _run_local(
    logs: Sequence[Path],
    options: ReplayOptions,
    workers: int,
    finished: Callable[[int, tuple[dict | None, str | None]], None],
) -> None:
    if workers <= 1 or len(logs) <= 1:
        for i, log in enumerate(logs):
            finished(i, replay_one(log, options))
        return
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=min(workers, len(logs))) as pool:
        futs = {pool.submit(replay_one, log, options): i for i, log in enumerate(logs)}
        try:
            for fut in as_completed(futs):
                finished(futs[fut], fut.result())
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _run_dask(
    logs: Sequence[Path],
    options: ReplayOptions,
    scheduler: str,
    finished: Callable[[int, tuple[dict | None, str | None]], None],
) -> None:
    """On a Dask cluster: every worker must see the log paths (a shared file system)."""
    from distributed import Client, as_completed

    try:
        client = Client(scheduler, timeout="5s")
    except OSError as e:
        raise ConfigError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from e
    try:
        futs = {
            client.submit(replay_one, Path(log).resolve(), options, pure=False): i
            for i, log in enumerate(logs)
        }
        for fut in as_completed(futs):
            finished(futs[fut], fut.result())
    finally:
        client.close()


def replay_many(
    logs: Sequence[Path],
    options: ReplayOptions,
    out_dir: Path,
    *,
    workers: int | None = 1,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list[dict], list[str]]:
    """Replay several logs: one JSON per log in out_dir (<log stem>.json, written as each
    finishes) and a table in log order (replay.md). Locally in ``workers`` processes (None:
    one per core), or on the Dask scheduler at ``scheduler``. A log that cannot be replayed
    is reported (one line) and skipped. progress(done, total) after each log. Returns
    (results in log order, problems)."""
    import json

    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    stems = [Path(log).stem for log in logs]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise ConfigError(
            f"several logs are named {dup[0]}.mcap: their JSONs would overwrite each other in "
            f"{out_dir}; replay them into different --out directories"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    got: list[tuple[dict | None, str | None] | None] = [None] * len(logs)
    done = 0

    def finished(i: int, res: tuple[dict | None, str | None]) -> None:
        nonlocal done
        got[i] = res
        r, problem = res
        if r is not None:
            (out_dir / f"{stems[i]}.json").write_text(
                json.dumps(r, indent=2, allow_nan=False) + "\n"
            )
        else:
            logger.warning("skipped %s: %s", logs[i], problem)
        done += 1
        if progress is not None:
            progress(done, len(logs))

    if progress is not None:
        progress(0, len(logs))
    if scheduler:
        _run_dask(logs, options, scheduler, finished)
    else:
        _run_local(logs, options, workers or (os.cpu_count() or 1), finished)
    results, problems = [], []
    rows = ["| log | poses | landmarks | best sigma (m) | error (m) |", "|---|---|---|---|---|"]
    for log, res in zip(logs, got, strict=True):
        assert res is not None  # every log finished above
        r, problem = res
        if r is None:
            problems.append(f"{log}: {problem}")
            continue
        results.append(r)
        lm = r["landmarks"][0] if r["landmarks"] else None
        err = r["landmark_error_m"]
        rows.append(
            f"| {log} | {r['n_poses']} | {len(r['landmarks'])} | "
            f"{'-' if lm is None else format(lm['sigma_m'], '.3f')} | "
            f"{'-' if err is None else format(err, '.3f')} |"
        )
    for p in problems:
        rows.append(f"| {p.split(': ', 1)[0]} | unreadable: {p.split(': ', 1)[-1]} | | | |")
    (out_dir / "replay.md").write_text("\n".join(rows) + "\n")
    return results, problems


def replay_command(
    logs: Sequence[Path],
    options: ReplayOptions,
    *,
    json_path: Path | None = None,
    out_dir: Path | None = None,
    config: Path | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
) -> int:
    """`oio-slam replay LOG...`: one log (its JSON to json_path), or several with out_dir
    (in ``workers`` local processes, default one per core, or on the Dask ``scheduler``;
    a progress bar on a terminal).

    config: a trial TOML: its [frontend] and [estimator] tables apply, and its
    range_calibration when options has none.
    Returns 0, or 1 when some logs of several could not be read (each reported in one line).
    """
    from oio_slam.app.run import prepare_outputs, write_json

    if config is not None:
        from dataclasses import replace

        from oio_slam.app.pipeline import load_trial_config

        stages = load_trial_config(config)
        calib = options.range_calibration or stages.trial.range_calibration
        options = replace(options, range_calibration=calib, stages=stages)
    if len(logs) > 1 and out_dir is None:
        raise ConfigError("several logs need --out DIR (one JSON per log); --json is for one log")
    one_log = (options.tum, options.rrd, options.landmarks_csv)
    if len(logs) > 1 and any(p is not None for p in one_log):
        raise ConfigError(
            "--tum, --rrd and --landmarks take one log; replay the logs one at a time"
        )
    files = [p for p in (json_path, *one_log) if p is not None and str(p) != "-"]
    if options.tum is not None:
        files.append(truth_tum_path(options.tum))
    prepare_outputs(files)
    if out_dir is not None:
        from tqdm import tqdm

        bar = tqdm(total=len(logs), desc="replays", unit="log", disable=None)

        def progress(done: int, _total: int) -> None:
            bar.n = done
            bar.refresh()

        from tqdm.contrib.logging import logging_redirect_tqdm

        try:
            with logging_redirect_tqdm():  # log lines print above the bar, not through it
                results, problems = replay_many(
                    logs, options, out_dir, workers=workers, scheduler=scheduler, progress=progress
                )
        finally:
            bar.close()
        for p in problems:
            print(f"oio-slam replay: skipped {p}", file=sys.stderr)
        for r in results:
            print(describe(Path(r["log"]), r))
        print(f"wrote {len(results)} replays to {out_dir} (table: {out_dir / 'replay.md'})")
        if json_path is not None:
            write_json({"replays": results, "skipped": problems}, json_path)
        return 1 if problems else 0
    out = replay_log(logs[0], options)
    print(describe(logs[0], out), file=sys.stderr if str(json_path) == "-" else sys.stdout)
    write_json(out, json_path)
    return 0
