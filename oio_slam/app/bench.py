"""The experiment grid behind ``oio-slam bench``: every policy x sensor x N seeded trials.

Each trial is independent (its own seed, its own purged room and plume development), so
trials run in local worker processes or on a Dask distributed cluster. The grid's inputs are
checked in this process before anything is spawned (:func:`prepare_grid`): policy and sensor
names, the scenario (name or TOML), an external ``--plume`` (imported and probed once at
t = 0), trial count and seed.

Outputs under ``--out``:

* ``trials.jsonl``: one row per trial, appended and flushed as each trial finishes, so an
  interrupted grid keeps what it ran; ``--resume`` continues it without redoing finished
  trials (matched on :func:`oio_slam.app.bench_rows.job_key`: algo, sensor, seed, scenario,
  plume, time limit, RL model, range calibration, task, the shuffle switch and the --config
  tables; crashed trials are retried);
* built from that file at the end: ``results.json`` (``{"trials": [...], "summary": {...}}``,
  each trial with the trial summary keys), ``results.csv``, ``summary.md`` (per cell:
  declared success with a 95 % Wilson interval, false declarations, time to declare,
  declared error, the paper's first-pass metric, path length, decision time) and PNG plots.

A crashed trial is a row with its reason (every summary key present, null where unknown);
a grid with crashed trials ends with an error once its outputs are written.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

# used here; the rest re-exported under the names the grid had before the rows and report split
from oio_slam.app.bench_report import (  # noqa: F401  (re-exported)
    summarise,
    summarise_cell,
    summary_markdown,
    wilson_interval,
    write_outputs,
)
from oio_slam.app.bench_rows import (  # noqa: F401  (re-exported)
    CRASH_PREFIX,
    PAPER_RESULTS,
    PAPER_SCENARIO,
    ROWS_FILE,
    WALL_TIME_KEYS,
    RowLog,
    config_tables,
    crash_row,
    grid_fields,
    is_crash,
    is_shuffled,
    job_key,
    job_spec,
    row_key,
    row_keys,
    spec_key,
)
from oio_slam.config import TASKS
from oio_slam.errors import ConfigError, OioSlamError

if TYPE_CHECKING:
    from oio_slam.config import TrialConfig
    from oio_slam.sim.scenario import Scenario

logger = logging.getLogger(__name__)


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
