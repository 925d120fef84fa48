"""The rows of the experiment grid (``oio-slam bench``): one trial summary per row, what makes
two rows the same trial (``--resume`` matches on it), the row of a crashed trial, and the
append-only ``trials.jsonl`` file they live in. The grid itself is
:mod:`oio_slam.app.bench`; its statistics, report and plots :mod:`oio_slam.app.bench_report`.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping
from pathlib import Path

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
    [safety], [nose]; the shuffle switch apart, it has its own key) and the [trial] fields the key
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
    for name in ("frontend", "estimator", "policy", "loop", "arm", "safety", "nose"):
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
