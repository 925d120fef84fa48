"""The experiment grid behind ``oio-slam bench``: every policy x sensor x N seeded trials.

Each trial is independent (its own seed, its own purged room and plume development), so
trials run in local worker processes or on a Dask distributed cluster. The grid's inputs are
checked in this process before anything is spawned (:func:`prepare_grid`): policy and sensor
names, the scenario (name or TOML), an external ``--plume`` (imported and probed once at
t = 0), trial count and seed.

Outputs under ``--out``:

* ``trials.jsonl``: one row per trial, appended and flushed as each trial finishes, so an
  interrupted grid keeps what it ran; ``--resume`` continues it without redoing finished
  trials (matched on algo, sensor, seed, scenario, plume, time limit and RL model; crashed
  trials are retried);
* built from that file at the end: ``results.json`` (``{"trials": [...], "summary": {...}}``,
  each trial with the trial summary keys), ``results.csv``, ``summary.md`` (per cell:
  declared success with a 95 % Wilson interval, false declarations, time to declare,
  declared error, the paper's first-pass metric, path length, decision time) and PNG plots.

A crashed trial is a row with its reason (every summary key present, null where unknown);
a grid with crashed trials ends with an error once its outputs are written.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from oio_slam.config import TASKS
from oio_slam.errors import ConfigError, OioSlamError

if TYPE_CHECKING:
    from oio_slam.config import TrialConfig
    from oio_slam.sim.scenario import Scenario

logger = logging.getLogger(__name__)

#: The paper's Table of results (real SO-style 5-DoF arm, 5 trials per cell, source 2 m from
#: the shoulder, 60 s limit, 10 cm success): mean and std of the first pass [s].
PAPER_RESULTS = {
    ("gradient", "ec"): (38.6, 4.2),
    ("gradient", "mox"): (24.6, 4.1),
    ("beliefmap", "ec"): (36.4, 6.4),
    ("beliefmap", "mox"): (24.4, 4.3),
    ("rl", "ec"): (32.8, 8.1),
    ("rl", "mox"): (21.0, 8.1),
}
#: The scenario the paper's protocol is packaged as; its figures are shown for it only.
PAPER_SCENARIO = "default"
#: File of trial rows under --out, one JSON object a line, appended as trials finish.
ROWS_FILE = "trials.jsonl"
#: Measured (not simulated) fields of a row: they differ between two runs of one trial.
WALL_TIME_KEYS = ("wall_s", "decision_ms_median", "decision_ms_p99")
CRASH_PREFIX = "crashed: "
_Z95 = 1.959963984540054  # standard normal quantile of 0.975


# ---- rows ------------------------------------------------------------------------------------
def job_spec(job):
    """The TrialSpec of a grid job (a TrialSpec, or a TrialConfig from --config or with a
    [loop] table)."""
    return getattr(job, "trial", job)


def is_shuffled(job) -> bool:
    """The job runs the shuffled-readings ablation (LoopConfig.shuffle_readings)."""
    return bool(getattr(job, "loop", {}).get("shuffle_readings", False))


def crash_row(spec, reason: str, *, wall_s: float = 0.0) -> dict:
    """A trial that raised instead of finishing, as a row with every trial summary key.

    spec: the trial's job (a TrialSpec, its time_limit_s and success_radius_m resolved, or a
    TrialConfig holding one). Outcomes that did not happen are False (no success, no
    declaration); everything unknown is None. This is the one list of the summary keys in
    this module: the CSV columns come from it.
    """
    job, spec = spec, job_spec(spec)
    return {
        "algo": spec.algo,
        "sensor": spec.sensor,
        "seed": spec.seed,
        "success": False,
        "time_to_localize_s": None,
        "time_limit_s": spec.time_limit_s,
        "success_radius_m": spec.success_radius_m,
        "final_distance_m": None,
        "landmark_error_m": None,
        "landmark_sigma_m": None,
        "n_steps": None,
        "wall_s": float(wall_s),
        "oracle_time_s": None,
        "reason": CRASH_PREFIX + reason,
        "declared_found_s": None,
        "n_landmarks": None,
        "first_pass_s": None,
        "declared": False,
        "declared_s": None,
        "declared_position_m": None,
        "declared_error_m": None,
        "declared_sigma_m": None,
        "declared_source_index": None,
        "declared_success": False,
        "false_declaration": False,
        "path_length_m": None,
        "decision_ms_median": None,
        "decision_ms_p99": None,
        "first_landmark_s": None,
        "bank": None,
        "ospa_m": None,
        "cardinality_error": None,
        "map": None,
        "task": spec.task,
        "final_fingertip_distance_m": None,
        "min_sensor_distance_m": None,
        "frontend_dropped": None,
        "ik_unreached": None,
        "safety_refusals": None,
        "source_m": None,
        "range_calibration": spec.range_calibration,
        **grid_fields(job),
    }


#: TrialSpec fields that change a trial but have no place of their own in :func:`job_key`
#: (a --config [trial] table may set them); keyed under "trial" when not at their default
_UNKEYED_TRIAL_FIELDS = ("sensor_lag_steps", "urdf", "target_strength_db")


def config_tables(job) -> str | None:
    """The job's --config override tables ([frontend], [estimator], [policy], [loop], [arm],
    [safety]; the shuffle switch apart, it has its own key) and the [trial] fields the key
    does not hold otherwise (``_UNKEYED_TRIAL_FIELDS``, when not at their default) as
    canonical JSON, or None when it has none: two grids run with different --config files
    are different trials."""
    from oio_slam.trial import TrialSpec

    tables = {}
    spec, default = job_spec(job), TrialSpec()
    trial = {
        f: getattr(spec, f)
        for f in _UNKEYED_TRIAL_FIELDS
        if getattr(spec, f, None) != getattr(default, f)
    }
    if trial:
        tables["trial"] = trial
    for name in ("frontend", "estimator", "policy", "loop", "arm", "safety"):
        table = _plain(getattr(job, name, {}))
        if name == "loop":
            table.pop("shuffle_readings", None)
        if table:
            tables[name] = table
    return json.dumps(tables, sort_keys=True, separators=(",", ":")) if tables else None


def _plain(table) -> dict:
    """A (read-only, nested) config table as plain dicts."""
    return {k: _plain(v) if isinstance(v, Mapping) else v for k, v in dict(table).items()}


def grid_fields(job) -> dict:
    """What a row adds to the trial summary to say which grid cell and world it belongs to
    (whether its readings were shuffled in time, and the --config tables it ran with)."""
    spec = job_spec(job)
    return {
        "scenario": spec.scenario,
        "plume": spec.plume,
        "rl_model": spec.rl_model,
        "shuffle_readings": is_shuffled(job),
        "config_tables": config_tables(job),
    }


def row_keys() -> tuple[str, ...]:
    """Every key of a row, in report order (the crash row's keys)."""
    from oio_slam.trial import TrialSpec

    return tuple(crash_row(TrialSpec(), ""))


def is_crash(row: dict) -> bool:
    return str(row.get("reason") or "").startswith(CRASH_PREFIX)


#: How a trial summary names a packaged range calibration (a given file is named by its path).
_PACKAGED_CALIBRATION = "oio_slam/data/calibration/"


def job_key(
    algo: str,
    sensor: str,
    seed: int,
    scenario: str | None,
    plume: str | None,
    time_limit_s: float | None,
    rl_model: str | None,
    range_calibration: str | None = None,
    task: str = "seek",
    shuffle_readings: bool = False,
    config_tables: str | None = None,
) -> tuple:
    """What makes two trials the same trial (``--resume`` matches rows on it).
    range_calibration: the file given (None: the packaged one). config_tables: the --config
    override tables (:func:`config_tables`; None: none)."""
    limit = None if time_limit_s is None else float(time_limit_s)
    return (
        algo,
        sensor,
        int(seed),
        scenario,
        plume,
        limit,
        rl_model,
        range_calibration,
        task,
        bool(shuffle_readings),
        config_tables,
    )


def spec_key(job) -> tuple:
    spec = job_spec(job)
    return job_key(
        spec.algo,
        spec.sensor,
        spec.seed,
        spec.scenario,
        spec.plume,
        spec.time_limit_s,
        spec.rl_model,
        spec.range_calibration,
        spec.task,
        is_shuffled(job),
        config_tables(job),
    )


def row_key(row: dict) -> tuple:
    calib = row.get("range_calibration")
    if isinstance(calib, str) and calib.startswith(_PACKAGED_CALIBRATION):
        calib = None
    return job_key(
        row["algo"],
        row["sensor"],
        row["seed"],
        row.get("scenario"),
        row.get("plume"),
        row.get("time_limit_s"),
        row.get("rl_model"),
        calib,
        row.get("task") or "seek",
        row.get("shuffle_readings", False),
        row.get("config_tables"),
    )


def run_job(spec) -> dict:
    """Run one trial (a grid job: TrialSpec, or TrialConfig) in this process and return its
    row; never raises (a failed trial is a row with its reason)."""
    import time

    from oio_slam.trial import run_sim_trial

    t0 = time.perf_counter()
    try:
        row = run_sim_trial(spec)
    except Exception as e:  # one broken trial must not take the grid down; it is reported
        logger.exception("trial %s failed", job_spec(spec))
        return crash_row(spec, f"{type(e).__name__}: {e}", wall_s=time.perf_counter() - t0)
    row.update(grid_fields(spec))
    return row


class RowLog:
    """The grid's rows on disk (``trials.jsonl``): appended and flushed one trial at a time.

    A line that does not parse (the last one, when the process died while writing it) is
    skipped, counted in ``dropped`` and logged.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.dropped = 0

    def exists(self) -> bool:
        return self.path.is_file() and self.path.stat().st_size > 0

    def append(self, row: dict) -> None:
        line = json.dumps(row, allow_nan=False)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a", encoding="utf-8") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())

    def read(self) -> list[dict]:
        if not self.path.is_file():
            return []
        rows = []
        self.dropped = 0
        text = self.path.read_text(encoding="utf-8")
        for n, line in enumerate(text.splitlines(), start=1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                row = None
            if not isinstance(row, dict) or "algo" not in row:
                self.dropped += 1
                logger.warning("%s line %d is not a trial row (cut short?): skipped", self.path, n)
                continue
            rows.append(row)
        if text and not text.endswith("\n"):
            # a cut-short last line: end it so the next append starts a fresh line
            with self.path.open("a", encoding="utf-8") as f:
                f.write("\n")
        return rows


# ---- the grid --------------------------------------------------------------------------------
def accepted_algos() -> tuple[str, ...]:
    """The policies a trial accepts (the grid's default: all of them)."""
    from oio_slam.trial import ALGOS

    return tuple(ALGOS)


def accepted_sensors() -> tuple[str, ...]:
    from oio_slam.trial import SENSORS

    return tuple(SENSORS)


def packaged_scenarios() -> tuple[str, ...]:
    """Names of the scenarios shipped in oio_slam/data/scenarios."""
    root = resources.files("oio_slam") / "data" / "scenarios"
    return tuple(sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml")))


def parse_names(kind: str, text: str | Iterable[str]) -> tuple[str, ...]:
    """``--algos`` / ``--sensors`` (kind "algos" | "sensors"): comma-separated names, each one
    a trial accepts, none twice. Raises ConfigError naming the bad ones and the choices."""
    accepted = accepted_algos() if kind == "algos" else accepted_sensors()
    names = [s.strip() for s in text.split(",")] if isinstance(text, str) else list(text)
    return _names(kind, [s for s in names if s], accepted)


def _names(kind: str, names: Iterable[str], accepted: Sequence[str]) -> tuple[str, ...]:
    items = tuple(names)
    if not items:
        raise ConfigError(f"--{kind} is empty; choose from {','.join(accepted)}")
    bad = [s for s in items if s not in accepted]
    if bad:
        raise ConfigError(f"unknown {kind} {','.join(bad)}; choose from {','.join(accepted)}")
    if len(set(items)) != len(items):
        raise ConfigError(f"--{kind} names one twice: {','.join(items)}")
    return items


@dataclass(frozen=True, slots=True, kw_only=True)
class GridSpec:
    """What a grid runs.

    algos / sensors: policy and sensor names (every cell runs the same seeds). trials: per
    cell (>= 1). seed: the first trial seed (>= 0); a cell's trials are seed .. seed+trials-1.
    scenario: packaged scenario name or TOML path. plume: external ``module:factory`` or None
    (the scenario's built-in plume). rl_model: trained RL table (.npz) for ``rl``, or None
    (trained in memory). time_limit_s: override of the scenario's limit [s], or None.
    task: "seek" or "map" (every trial maps its world and is scored with OSPA).
    range_calibrations: range-model TOMLs, one per sensor kind of the grid (empty: the
    packaged ones). config: a trial configuration TOML applied to every trial (its [trial]
    table gives what the grid's own fields leave open; its stage, [arm] and [safety] tables
    apply as they do to ``oio-slam run``). shuffle_readings: every trial runs the ablation
    that permutes its readings in time (LoopConfig.shuffle_readings).
    """

    algos: tuple[str, ...]
    sensors: tuple[str, ...]
    trials: int = 20
    seed: int = 0
    scenario: str = PAPER_SCENARIO
    plume: str | None = None
    rl_model: str | None = None
    time_limit_s: float | None = None
    task: str = "seek"
    range_calibrations: tuple[str, ...] = ()
    config: str | None = None
    shuffle_readings: bool = False

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"unknown --task {self.task!r}; choose from {', '.join(TASKS)}")
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise ConfigError(f"--trials must be an integer >= 1, got {self.trials!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"--seed must be an integer >= 0, got {self.seed!r}")
        limit = self.time_limit_s
        if limit is not None and not (math.isfinite(limit) and limit > 0):
            raise ConfigError(f"--time-limit must be a positive number of seconds, got {limit!r}")
        if not self.scenario:
            raise ConfigError("--scenario is empty; give a packaged scenario name or a TOML path")
        object.__setattr__(self, "algos", _names("algos", self.algos, accepted_algos()))
        object.__setattr__(self, "sensors", _names("sensors", self.sensors, accepted_sensors()))


@dataclass(frozen=True, slots=True)
class GridSetup:
    """A checked grid: its spec, the loaded scenario and the resolved protocol.

    time_limit_s / success_radius_m: what every trial runs [s, m]. scenario_label: the
    scenario as the report names it (packaged name, or path and its name).
    """

    grid: GridSpec
    scenario: Scenario
    time_limit_s: float
    success_radius_m: float
    scenario_label: str
    #: range calibration file per sensor kind (kinds not named use the packaged one)
    calibrations: Mapping[str, str] = field(default_factory=dict)
    #: the --config trial configuration (None: none)
    config: TrialConfig | None = None

    @property
    def paper_applies(self) -> bool:
        """The paper's figures compare only with its own setup: the packaged default scenario
        with its plume and its time limit."""
        return (
            self.grid.scenario == PAPER_SCENARIO
            and self.grid.plume is None
            and self.time_limit_s == self.scenario.protocol.time_limit_s
        )

    @property
    def plume_label(self) -> str:
        if self.grid.plume is not None:
            return f"external plume {self.grid.plume}"
        return f"built-in {self.scenario.plume_model} plume"

    def jobs(self) -> list:
        """Every trial of the grid as a TrialSpec, cell by cell, seeds in order (the same seeds
        in every cell: cells differ by policy and sensor, not by the luck of the draw)."""
        from oio_slam.config import TrialConfig
        from oio_slam.trial import TrialSpec

        g = self.grid
        base = TrialSpec() if self.config is None else self.config.trial
        specs = [
            dataclasses.replace(
                base,
                algo=a,
                sensor=s,
                seed=g.seed + i,
                scenario=g.scenario,
                plume=g.plume,
                rl_model=g.rl_model if g.rl_model is not None else base.rl_model,
                time_limit_s=self.time_limit_s,
                success_radius_m=self.success_radius_m,
                range_calibration=self.calibrations.get(s),
                source_at=None,
                task=g.task,
            )
            for a in g.algos
            for s in g.sensors
            for i in range(g.trials)
        ]
        if self.config is None and not g.shuffle_readings:
            return specs
        config = TrialConfig() if self.config is None else self.config
        loop = dict(config.loop)
        if g.shuffle_readings:
            loop["shuffle_readings"] = True
        return [dataclasses.replace(config, trial=spec, loop=loop) for spec in specs]


def prepare_grid(grid: GridSpec) -> GridSetup:
    """Check everything a grid needs before any trial is spawned: load the scenario, import
    and probe an external plume once (its factory at the first seed, queried at t = 0), check
    the RL model file. Raises ConfigError / PlumeError naming the problem."""
    from oio_slam.sim.scenario import load_scenario

    scenario = load_scenario(grid.scenario)
    if grid.plume is not None:
        from oio_slam.sim.loader import load_plume_factory

        load_plume_factory(grid.plume, grid.seed)
    if grid.rl_model is not None and not Path(grid.rl_model).is_file():
        raise ConfigError(
            f"--rl-model {grid.rl_model} does not exist; train one with `oio-slam train`"
        )
    config = _grid_config(grid)
    trial = None if config is None else config.trial
    proto = scenario.protocol
    time_limit = float(
        grid.time_limit_s
        if grid.time_limit_s is not None
        else trial.time_limit_s
        if trial is not None and trial.time_limit_s is not None
        else proto.time_limit_s
    )
    radius = float(
        trial.success_radius_m
        if trial is not None and trial.success_radius_m is not None
        else proto.success_radius_m
    )
    path = Path(grid.scenario)
    is_file = path.suffix == ".toml" or path.exists()  # as load_scenario decides
    label = f"{grid.scenario} ({scenario.name})" if is_file else grid.scenario
    files = grid.range_calibrations
    if not files and trial is not None and trial.range_calibration is not None:
        files = (trial.range_calibration,)
    calibrations = _calibrations(files, grid.sensors)
    return GridSetup(grid, scenario, time_limit, radius, label, calibrations, config)


def _grid_config(grid: GridSpec) -> TrialConfig | None:
    """The --config file, checked for every policy of the grid ([policy] fits one only)."""
    if grid.config is None:
        return None
    from oio_slam.app.pipeline import load_trial_config

    config = load_trial_config(grid.config)
    if config.policy and len(grid.algos) > 1:
        raise ConfigError(
            f"{grid.config} [policy] configures one policy, but the grid runs "
            f"{', '.join(grid.algos)}: pass --algos with one of them"
        )
    for algo in grid.algos:
        load_trial_config(grid.config, algo=algo)
    return config


def _calibrations(files: Sequence[str], sensors: Sequence[str]) -> dict[str, str]:
    """{sensor kind: calibration file} for the grid's sensors; a one-line ConfigError for a
    file of a kind the grid does not run, two files of one kind, or a kind left without one."""
    from oio_slam.app.pipeline import load_calibration, range_calibration_sensor

    out: dict[str, str] = {}
    for f in files:
        kind = range_calibration_sensor(f)
        if kind is None:
            if len(sensors) > 1 or len(files) > 1:
                raise ConfigError(
                    f"range calibration {f} does not say its sensor kind (no sensor key): "
                    'add sensor = "mox" or "ec" to it, or run one --sensors'
                )
            kind = sensors[0]
        if kind not in sensors:
            raise ConfigError(
                f"range calibration {f} is for the {kind} sensor, but the grid runs "
                f"{', '.join(sensors)}: pass --sensors {kind}, or a calibration of "
                f"{' or '.join(sensors)}"
            )
        if kind in out:
            raise ConfigError(f"two range calibrations for {kind}: {out[kind]} and {f}")
        load_calibration(kind, path=f)  # a malformed file fails here, before any trial
        out[kind] = str(f)
    missing = [s for s in sensors if s not in out]
    if out and missing:
        raise ConfigError(
            f"--range-calibration gives none for {', '.join(missing)}: pass one per sensor "
            f"kind, or --sensors {','.join(out)}"
        )
    return out


def run_jobs(
    jobs: list,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    on_row: Callable[[int, dict], None] | None = None,
) -> list[dict]:
    """Run trials (TrialSpecs) locally in processes or on a Dask cluster at ``scheduler``.

    on_row(index, row) is called here, in this process, as each trial finishes (any order);
    the returned list keeps job order.
    """
    results: list[dict | None] = [None] * len(jobs)

    def finished(i: int, row: dict) -> None:
        results[i] = row
        if on_row is not None:
            on_row(i, row)

    if not jobs:
        return []
    if scheduler:
        _run_dask(jobs, scheduler, finished)
    else:
        if workers is not None and workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {workers}")
        workers = workers or min(len(jobs), os.cpu_count() or 1)
        if workers <= 1:
            for i, j in enumerate(jobs):
                finished(i, run_job(j))
        else:
            _run_pool(jobs, workers, finished)
    return results  # type: ignore[return-value]


def _run_pool(jobs: list, workers: int, finished: Callable[[int, dict], None]) -> None:
    from concurrent.futures import as_completed
    from concurrent.futures.process import BrokenProcessPool

    pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)))
    try:
        futs = {pool.submit(run_job, j): i for i, j in enumerate(jobs)}
        for fut in as_completed(futs):
            finished(futs[fut], fut.result())
    except BrokenProcessPool as e:
        _stop_workers(pool)
        raise OioSlamError(
            f"a trial's worker process died ({e}); the finished trials are saved: "
            "rerun with --resume (--workers 1 shows the failing trial)"
        ) from e
    except BaseException:
        _stop_workers(pool)  # interrupted: running trials stop, queued ones never start
        raise
    pool.shutdown(wait=True)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    terminate = getattr(pool, "terminate_workers", None)  # Python >= 3.14
    procs = list((getattr(pool, "_processes", None) or {}).values())  # before shutdown drops them
    pool.shutdown(wait=False, cancel_futures=True)
    if terminate is not None:
        terminate()
        return
    for proc in procs:
        proc.terminate()


def _run_dask(jobs: list, scheduler: str, finished: Callable[[int, dict], None]) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError as e:  # pragma: no cover - dask is a core dependency
        raise ConfigError(
            "--scheduler needs dask.distributed: pip install 'dask[distributed]'"
        ) from e
    try:
        client = Client(scheduler, timeout="5s")
    except OSError as e:
        raise ConfigError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from e
    try:
        futures = {client.submit(run_job, j, pure=False): i for i, j in enumerate(jobs)}
        for fut in as_completed(futures):
            finished(futures[fut], fut.result())
    finally:
        client.close()


@dataclass(frozen=True, slots=True)
class GridResult:
    """A finished grid: its rows in job order, the summary, the files written, how many
    trials ran now, were taken from an earlier run (--resume) or crashed, and how many lines
    of the rows file were not rows (cut short) and were skipped."""

    trials: list[dict]
    summary: dict
    paths: list[Path]
    n_run: int
    n_reused: int
    n_crashed: int = 0
    n_dropped: int = 0


def run_grid(
    setup: GridSetup,
    out: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> GridResult:
    """Run (or with ``resume`` continue) a checked grid, appending each finished trial to
    ``out/trials.jsonl``, then build results.json, results.csv, summary.md and the plots
    from that file. progress(done, total) counts trials, those taken from the file included.
    """
    log = RowLog(out / ROWS_FILE)
    jobs = setup.jobs()
    if log.exists() and not resume:
        raise ConfigError(
            f"{log.path} holds trials of an earlier grid: pass --resume to "
            "continue it, or choose another --out"
        )
    finished = {row_key(r) for r in log.read() if not is_crash(r)} if resume else set()
    todo = [j for j in jobs if spec_key(j) not in finished]
    n_reused = len(jobs) - len(todo)
    if resume:
        logger.info(
            "resume: %d of %d trials already in %s, %d to run",
            n_reused,
            len(jobs),
            log.path,
            len(todo),
        )
    done = n_reused
    if progress is not None:
        progress(done, len(jobs))

    def on_row(_i: int, row: dict) -> None:
        nonlocal done
        log.append(row)
        done += 1
        if progress is not None:
            progress(done, len(jobs))

    try:
        run_jobs(todo, workers=workers, scheduler=scheduler, on_row=on_row)
    except KeyboardInterrupt:
        logger.warning(
            "interrupted: %d of %d trials are saved in %s; rerun with --resume to finish",
            done,
            len(jobs),
            log.path,
        )
        raise
    latest = {row_key(r): r for r in log.read()}
    missing = [j for j in jobs if spec_key(j) not in latest]
    if missing:  # pragma: no cover - every job appended a row above
        raise OioSlamError(f"{len(missing)} trials have no row in {log.path}; rerun with --resume")
    trials = [latest[spec_key(j)] for j in jobs]
    summary = summarise(trials, setup)
    paths = [log.path, *write_outputs(out, trials, summary)]
    return GridResult(
        trials,
        summary,
        paths,
        n_run=len(todo),
        n_reused=n_reused,
        n_crashed=sum(is_crash(t) for t in trials),
        n_dropped=log.dropped,
    )


# ---- statistics ------------------------------------------------------------------------------
def wilson_interval(k: int, n: int, z: float = _Z95) -> tuple[float, float] | None:
    """Wilson score interval of a binomial proportion k/n (95 % by default); None if n = 0."""
    if n <= 0:
        return None
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    lo = 0.0 if k <= 0 else max(0.0, centre - half)
    hi = 1.0 if k >= n else min(1.0, centre + half)
    return lo, hi


def _values(rows: list[dict], key: str) -> np.ndarray:
    return np.array([r[key] for r in rows if r.get(key) is not None], dtype=float)


def _stat(a: np.ndarray, fn) -> float | None:
    return float(fn(a)) if a.size else None


def _std(a: np.ndarray) -> float | None:
    return float(a.std(ddof=1)) if a.size > 1 else None


def summarise_cell(rows: list[dict], paper: tuple[float, float] | None) -> dict:
    """The report of one (algo, sensor) cell. Rates are over all its trials (a crashed trial
    counts as unsuccessful); times are over the trials that achieved them."""
    n = len(rows)
    ran = [r for r in rows if not is_crash(r)]
    declared = [r for r in ran if r.get("declared")]
    good = [r for r in declared if r.get("declared_success")]
    first = [r for r in ran if r.get("success")]
    n_false = sum(bool(r.get("false_declaration")) for r in ran)
    t_declare = _values(good, "declared_s")
    t_first = _values(first, "first_pass_s")
    ci = wilson_interval(len(good), n)
    ci_first = wilson_interval(len(first), n)
    return {
        "algo": rows[0]["algo"],
        "sensor": rows[0]["sensor"],
        "n": n,
        "n_crashed": n - len(ran),
        "declared_success_n": len(good),
        "declared_success_rate": len(good) / n if n else None,
        "declared_success_ci95": None if ci is None else list(ci),
        "declared_n": len(declared),
        "false_declarations": n_false,
        "false_declaration_rate": n_false / n if n else None,
        "declare_time_mean_s": _stat(t_declare, np.mean),
        "declare_time_std_s": _std(t_declare),
        "declare_time_median_s": _stat(t_declare, np.median),
        "declared_error_median_m": _stat(_values(declared, "declared_error_m"), np.median),
        "first_pass_success_n": len(first),
        "first_pass_success_rate": len(first) / n if n else None,
        "first_pass_success_ci95": None if ci_first is None else list(ci_first),
        "first_pass_time_mean_s": _stat(t_first, np.mean),
        "first_pass_time_std_s": _std(t_first),
        "first_pass_time_median_s": _stat(t_first, np.median),
        "path_length_median_m": _stat(_values(ran, "path_length_m"), np.median),
        "decision_ms_median": _stat(_values(ran, "decision_ms_median"), np.median),
        "decision_ms_p99_max": _stat(_values(ran, "decision_ms_p99"), np.max),
        "landmark_error_median_m": _stat(_values(ran, "landmark_error_m"), np.median),
        "ospa_median_m": _stat(_values(ran, "ospa_m"), np.median),
        "cardinality_error_mean": _stat(_values(ran, "cardinality_error"), np.mean),
        "oracle_time_mean_s": _stat(_values(ran, "oracle_time_s"), np.mean),
        "paper_time_mean_s": None if paper is None else paper[0],
        "paper_time_std_s": None if paper is None else paper[1],
    }


def summarise(trials: list[dict], setup: GridSetup) -> dict:
    """The grid's summary: its setup (scenario, plume, protocol, n per cell) and one report
    per (algo, sensor) cell, cells in grid order."""
    cells: dict[str, dict] = {}
    for algo in setup.grid.algos:
        for sensor in setup.grid.sensors:
            rows = [t for t in trials if t["algo"] == algo and t["sensor"] == sensor]
            if not rows:
                continue
            paper = PAPER_RESULTS.get((algo, sensor)) if setup.paper_applies else None
            cells[f"{algo}/{sensor}"] = summarise_cell(rows, paper)
    ns = sorted({c["n"] for c in cells.values()})
    return {
        "scenario": setup.grid.scenario,
        "scenario_label": setup.scenario_label,
        "plume": setup.grid.plume,
        "plume_label": setup.plume_label,
        "task": setup.grid.task,
        "time_limit_s": setup.time_limit_s,
        "success_radius_m": setup.success_radius_m,
        "first_seed": setup.grid.seed,
        "trials_per_cell": ns[0] if len(ns) == 1 else ns,
        "n_trials": len(trials),
        "n_crashed": sum(is_crash(t) for t in trials),
        "paper_compared": setup.paper_applies,
        "setup": setup_text(setup),
        "cells": cells,
    }


# ---- report ----------------------------------------------------------------------------------
def _range_text(r: Sequence[float], unit: str, spec: str = ".2f") -> str:
    lo, hi = float(r[0]), float(r[1])
    return f"{lo:{spec}} {unit}" if lo == hi else f"{lo:{spec}}..{hi:{spec}} {unit}"


def setup_text(setup: GridSetup) -> str:
    """One paragraph saying what every trial of the grid ran, read from the scenario."""
    sc = setup.scenario
    proto = sc.protocol
    parts = [f"scenario {setup.scenario_label}, simulated SO-101 (example-robot-data URDF)"]
    if setup.grid.plume is not None:
        parts.append(
            f"world from the external plume {setup.grid.plume} (factory(seed); its first "
            "source is the target; the scenario's source placement and plume model are "
            "not used)"
        )
    else:
        wind = sc.puff.wind_mps if sc.plume_model == "puff" else sc.steady.wind_mps
        target = sc.sources[0]
        wind_text = ", ".join(f"{w:g}" for w in wind)
        parts.append(f"built-in {sc.plume_model} plume, mean wind ({wind_text}) m/s")
        parts.append(
            f"target drawn per seed at {_range_text(target.radius_m, 'm')} from the pan "
            f"axis, azimuth {_range_text(target.azimuth_rad, 'rad')}, height "
            f"{_range_text(target.z_m, 'm')}"
        )
        if len(sc.sources) > 1:
            parts.append(f"{len(sc.sources) - 1} other source(s) (vials beside the target)")
    parts.append(f"{proto.preroll_s:g} s of plume development before tracking")
    parts.append(f"{setup.time_limit_s:g} s limit")
    parts.append(f"success radius {setup.success_radius_m * 100:g} cm")
    parts.append(f"{sc.nose.sensing_period_s:g} s per sensing action")
    if setup.grid.shuffle_readings:
        parts.append("ABLATION: every trial's readings shuffled in time (--shuffle-readings)")
    if setup.grid.config is not None:
        parts.append(f"trial configuration {setup.grid.config} applied to every trial (--config)")
    if setup.grid.range_calibrations:
        parts.append("range calibrations " + ", ".join(setup.grid.range_calibrations))
    text = "Setup: " + "; ".join(parts) + "."
    text += (
        " A trial runs until the policy declares the source or the time limit. Declared "
        "success: the declared position and a sensor both within the success radius of the "
        "target, before the limit; a declaration that misses is a false declaration. First "
        "pass (the paper's metric): a sensor within the success radius at any time."
    )
    if setup.paper_applies:
        text += (
            " The paper's first-pass figures are from 5 trials per cell on a real arm in a "
            "real room; ours are from the simulator, so compare trends, not seconds."
        )
    return text


def _fmt(v, spec: str = ".1f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def _pct(rate, ci) -> str:
    if rate is None:
        return "-"
    return f"{rate * 100:.0f}% [{ci[0] * 100:.0f}, {ci[1] * 100:.0f}]"


def _mean_std(mean, std) -> str:
    if mean is None:
        return "-"
    return f"{mean:.1f}" if std is None else f"{mean:.1f} +- {std:.1f}"


def title_text(summary: dict) -> str:
    n = summary["trials_per_cell"]
    return (
        f"scenario {summary['scenario_label']}, {summary['plume_label']}, "
        f"{summary['time_limit_s']:g} s limit, n = {n} per cell"
    )


def summary_markdown(trials: list[dict], summary: dict) -> str:
    paper = summary["paper_compared"]
    head = [
        "algo",
        "sensor",
        "n",
        "declared success [95% CI]",
        "false decl. (rate)",
        "time to declare mean +- std (median) s",
        "declared err median (m)",
        "first pass success",
        "first pass mean +- std (s)",
    ]
    if paper:
        head.append("paper first pass mean +- std (s)")
    head += ["path median (m)", "decision ms median / max p99", "oracle (s)"]
    lines = [
        f"# oio_slam experiment grid: {title_text(summary)}",
        "",
        summary["setup"],
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for c in summary["cells"].values():
        n_crash = f" ({c['n_crashed']} crashed)" if c["n_crashed"] else ""
        declare = _mean_std(c["declare_time_mean_s"], c["declare_time_std_s"])
        if c["declare_time_median_s"] is not None:
            declare += f" ({c['declare_time_median_s']:.1f})"
        row = [
            c["algo"],
            c["sensor"],
            f"{c['n']}{n_crash}",
            _pct(c["declared_success_rate"], c["declared_success_ci95"]),
            f"{c['false_declarations']} ({_fmt(c['false_declaration_rate'] * 100, '.0f')}%)",
            declare,
            _fmt(c["declared_error_median_m"], ".3f"),
            _pct(c["first_pass_success_rate"], c["first_pass_success_ci95"]),
            _mean_std(c["first_pass_time_mean_s"], c["first_pass_time_std_s"]),
        ]
        if paper:
            row.append(_mean_std(c["paper_time_mean_s"], c["paper_time_std_s"]))
        row += [
            _fmt(c["path_length_median_m"], ".2f"),
            f"{_fmt(c['decision_ms_median'], '.2f')} / {_fmt(c['decision_ms_p99_max'], '.2f')}",
            _fmt(c["oracle_time_mean_s"]),
        ]
        lines.append("| " + " | ".join(row) + " |")
    if summary.get("task") == "map":
        lines += [
            "",
            "Mapping task: the final landmark bank against every source, OSPA (cut-off 0.2 m, "
            "order 2; 0.2 m = nothing mapped) and cardinality error (landmarks minus sources).",
            "",
            "| algo | sensor | n | OSPA median (m) | cardinality error mean |",
            "|---|---|---|---|---|",
        ]
        for c in summary["cells"].values():
            lines.append(
                f"| {c['algo']} | {c['sensor']} | {c['n']} | {_fmt(c['ospa_median_m'], '.3f')} "
                f"| {_fmt(c['cardinality_error_mean'], '.2f')} |"
            )
    lines += [
        "",
        (
            "Rates are over all n trials of a cell (a crashed trial counts as "
            "unsuccessful); times are over the trials that achieved them; decision time "
            "is estimator plus policy per action (median of the trials' medians, largest "
            "of their 99th percentiles), wall time on the machine that ran the grid."
        ),
    ]
    crashed = [t for t in trials if is_crash(t)]
    if crashed:
        lines += ["", "## Crashed trials", ""]
        lines += [f"- {t['algo']}/{t['sensor']} seed {t['seed']}: {t['reason']}" for t in crashed]
    missed = [t for t in trials if not t.get("declared_success") and not is_crash(t)]
    if missed:
        lines += ["", "## Trials without a declared success", ""]
        for t in missed:
            line = f"- {t['algo']}/{t['sensor']} seed {t['seed']}: {t.get('reason', '')}"
            if t.get("false_declaration") and t.get("declared_error_m") is not None:
                line += f" (false declaration, error {t['declared_error_m']:.3f} m)"
            lines.append(line)
    return "\n".join(lines) + "\n"


def _csv_value(v):
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return v


def write_outputs(out: Path, trials: list[dict], summary: dict) -> list[Path]:
    """results.json, results.csv (every row key but the landmark bank), summary.md, plots."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    p = out / "results.json"
    text = json.dumps({"trials": trials, "summary": summary}, indent=2, allow_nan=False)
    p.write_text(text + "\n")
    paths.append(p)
    p = out / "results.csv"
    cols = [k for k in row_keys() if k not in ("bank", "map")]
    with p.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for t in trials:
            w.writerow({k: _csv_value(t.get(k)) for k in cols})
    paths.append(p)
    p = out / "summary.md"
    p.write_text(summary_markdown(trials, summary))
    paths.append(p)
    paths += _plots(out, trials, summary)
    return paths


# ---- plots -----------------------------------------------------------------------------------
_SENSOR_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple")


def _cell_positions(cells: list[dict]) -> tuple[list[float], list[float], list[str]]:
    """x of each cell (algos grouped, a gap between algos), algo tick positions and labels."""
    xs, ticks, labels = [], [], []
    x = 0.0
    algos = list(dict.fromkeys(c["algo"] for c in cells))
    for algo in algos:
        group = [c for c in cells if c["algo"] == algo]
        start = x
        for _ in group:
            xs.append(x)
            x += 1.0
        ticks.append((start + x - 1.0) / 2)
        labels.append(algo)
        x += 0.6
    return xs, ticks, labels


def _legend_outside(ax) -> None:
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)


def _plots(out: Path, trials: list[dict], summary: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = list(summary["cells"].values())
    sensors = list(dict.fromkeys(c["sensor"] for c in cells))
    colour = {s: _SENSOR_COLOURS[i % len(_SENSOR_COLOURS)] for i, s in enumerate(sensors)}
    xs, ticks, labels = _cell_positions(cells)
    width = max(7.0, 0.8 * len(cells) + 4.5)
    title = title_text(summary)
    paths = []

    # success rates with 95 % Wilson intervals: declared success (solid), first pass (hatched)
    fig, ax = plt.subplots(figsize=(width, 4.2))
    seen: set[str] = set()
    for x, c in zip(xs, cells, strict=True):
        bars = (
            (
                -0.2,
                c["declared_success_rate"],
                c["declared_success_ci95"],
                None,
                "declared success",
            ),
            (0.2, c["first_pass_success_rate"], c["first_pass_success_ci95"], "//", "first pass"),
        )
        for dx, rate, ci, hatch, what in bars:
            label = f"{what}, {c['sensor']}"
            yerr = [[max(rate - ci[0], 0.0) * 100], [max(ci[1] - rate, 0.0) * 100]]
            ax.bar(
                x + dx,
                rate * 100,
                width=0.38,
                color=colour[c["sensor"]],
                hatch=hatch,
                alpha=1.0 if hatch is None else 0.45,
                edgecolor="black",
                linewidth=0.5,
                label=None if label in seen else label,
            )
            ax.errorbar(x + dx, rate * 100, yerr=yerr, fmt="none", ecolor="black", capsize=3, lw=1)
            seen.add(label)
    ax.set_xticks(ticks, labels)
    ax.set_ylabel("success rate [%] (95 % Wilson interval)")
    ax.set_ylim(0, 105)
    ax.set_title(f"success\n{title}", fontsize=9)
    _legend_outside(ax)
    fig.tight_layout()
    p = out / "success_rate.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)

    for key, cell_key, fname, ylabel, what, none in (
        (
            "declared_s",
            "declared_success",
            "time_to_declare.png",
            "time to declare [s] (declared successes)",
            "time to declare",
            "no declared success",
        ),
        (
            "first_pass_s",
            "success",
            "first_pass.png",
            "first pass [s] (trials with a first pass)",
            "first pass (the paper's metric)",
            "no first pass",
        ),
    ):
        fig, ax = plt.subplots(figsize=(width, 4.2))
        data = [
            [
                t[key]
                for t in trials
                if t["algo"] == c["algo"]
                and t["sensor"] == c["sensor"]
                and t.get(cell_key)
                and t.get(key) is not None
            ]
            for c in cells
        ]
        for s in sensors:
            idx = [i for i, c in enumerate(cells) if c["sensor"] == s and data[i]]
            if idx:
                bp = ax.boxplot(
                    [data[i] for i in idx],
                    positions=[xs[i] for i in idx],
                    widths=0.6,
                    patch_artist=True,
                    manage_ticks=False,
                    medianprops={"color": "black"},
                )
                for box in bp["boxes"]:
                    box.set(facecolor=colour[s], alpha=0.6)
                ax.plot([], [], "s", color=colour[s], alpha=0.6, label=s)
        for x, d in zip(xs, data, strict=True):
            ax.text(
                x,
                1.01,
                f"n={len(d)}",
                transform=ax.get_xaxis_transform(),
                ha="center",
                va="bottom",
                fontsize=7,
            )
        if key == "first_pass_s" and summary["paper_compared"]:
            first = True
            for x, c in zip(xs, cells, strict=True):
                if c["paper_time_mean_s"] is not None:
                    ax.errorbar(
                        x + 0.38,
                        c["paper_time_mean_s"],
                        yerr=c["paper_time_std_s"],
                        fmt="rs",
                        ms=4,
                        capsize=2,
                        label="paper (real arm, n=5)" if first else None,
                    )
                    first = False
        oracle_label = True
        for x, c in zip(xs, cells, strict=True):
            if c["oracle_time_mean_s"] is not None:
                ax.plot(
                    [x - 0.3, x + 0.3],
                    [c["oracle_time_mean_s"]] * 2,
                    "g-",
                    lw=1,
                    label="oracle (knows the source)" if oracle_label else None,
                )
                oracle_label = False
        if not any(data):
            ax.text(0.5, 0.5, none, transform=ax.transAxes, ha="center", va="center")
        ax.set_xticks(ticks, labels)
        ax.set_xlim(min(xs) - 0.8, max(xs) + 0.8)
        ax.set_ylim(0, summary["time_limit_s"] * 1.05)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{what}\n{title}", fontsize=9, pad=14)
        if ax.get_legend_handles_labels()[0]:
            _legend_outside(ax)
        fig.tight_layout()
        p = out / fname
        fig.savefig(p, dpi=120)
        plt.close(fig)
        paths.append(p)
    return paths


# ---- command ---------------------------------------------------------------------------------
def grid_from_args(args) -> GridSpec:
    """The GridSpec an ``oio-slam bench`` command line asks for (--algos / --sensors: names,
    comma-separated text, or None for every one a trial accepts)."""
    algos = accepted_algos() if args.algos is None else parse_names("algos", args.algos)
    sensors = accepted_sensors() if args.sensors is None else parse_names("sensors", args.sensors)
    config = getattr(args, "config", None)
    scenario = args.scenario
    if scenario is None and config is not None:
        from oio_slam.config import read_trial_config

        scenario = read_trial_config(config).trial.scenario  # the file's, when it names one
    return GridSpec(
        algos=algos,
        sensors=sensors,
        trials=args.trials,
        seed=args.seed,
        scenario=PAPER_SCENARIO if scenario is None else str(scenario),
        plume=args.plume,
        rl_model=None if args.rl_model is None else str(args.rl_model),
        time_limit_s=args.time_limit,
        task=args.task,
        range_calibrations=tuple(str(p) for p in getattr(args, "range_calibration", None) or ()),
        config=None if config is None else str(config),
        shuffle_readings=bool(getattr(args, "shuffle_readings", False)),
    )


def bench_command(args) -> dict:
    """``oio-slam bench``: check the grid, run it with a progress bar, print summary.md.

    Raises OioSlamError after writing the outputs when trials crashed (exit status 1)."""
    from tqdm import tqdm

    setup = prepare_grid(grid_from_args(args))
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    bar = tqdm(total=len(setup.jobs()), desc="trials", unit="trial", disable=None)

    def progress(done: int, total: int) -> None:
        bar.n = done
        bar.refresh()

    from tqdm.contrib.logging import logging_redirect_tqdm

    try:
        with logging_redirect_tqdm():  # log lines print above the bar, not through it
            result = run_grid(
                setup,
                args.out,
                workers=args.workers,
                scheduler=args.scheduler,
                resume=args.resume,
                progress=progress,
            )
    finally:
        bar.close()
    print((args.out / "summary.md").read_text())
    print("wrote " + ", ".join(str(p) for p in result.paths))
    if result.n_crashed:
        raise OioSlamError(
            f"{result.n_crashed} of {len(result.trials)} trials crashed (reasons in "
            f"{args.out / 'summary.md'}); fix the cause and rerun with --resume"
        )
    return result.summary


__all__ = [
    "PAPER_RESULTS",
    "GridResult",
    "GridSetup",
    "GridSpec",
    "RowLog",
    "accepted_algos",
    "bench_command",
    "crash_row",
    "parse_names",
    "prepare_grid",
    "run_grid",
    "run_job",
    "run_jobs",
    "summarise",
    "wilson_interval",
    "write_outputs",
]
