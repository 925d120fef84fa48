"""`oio-slam bench`: the grid runner in-process, in local processes and on a Dask cluster;
input checks before anything runs; rows written as trials finish and --resume."""

from __future__ import annotations

import json
import math

import pytest

from oio_slam.app import bench
from oio_slam.app.bench import (
    PAPER_RESULTS,
    WALL_TIME_KEYS,
    GridSpec,
    RowLog,
    crash_row,
    prepare_grid,
    run_grid,
    run_job,
    run_jobs,
    summarise,
    wilson_interval,
)
from oio_slam.cli import main
from oio_slam.errors import ConfigError, OioSlamError

PLUMES = """
import numpy as np


class Blob:
    def __init__(self, value=None, extra_point=False):
        self.sources_m = np.array([[0.10, -0.30, 0.15]])
        self.value = value
        self.extra_point = extra_point

    def concentration(self, t_s, points_m):
        p = np.asarray(points_m, dtype=float)
        c = 5.0 * np.exp(-0.5 * ((p - self.sources_m[0]) ** 2).sum(axis=1) / 0.15**2)
        if self.value is not None:
            c[:] = self.value
        return np.append(c, 0.0) if self.extra_point else c


def blob(seed):
    return Blob()


def nan_plume(seed):
    return Blob(value=float("nan"))


def negative_plume(seed):
    return Blob(value=-1.0)


def wrong_shape(seed):
    return Blob(extra_point=True)


def worker_dies_on_seed_1(seed):
    import multiprocessing
    import os

    if seed == 1 and multiprocessing.parent_process() is not None:
        os._exit(3)  # as a segfault in a native library would
    return Blob()


def odd_seeds_crash(seed):
    if seed % 2:
        raise RuntimeError("no recording for this seed")
    return Blob()
"""


@pytest.fixture
def plumes(tmp_path, monkeypatch):
    """A module of external plume factories, importable as bench_test_plumes."""
    d = tmp_path / "plumes"
    d.mkdir()
    (d / "bench_test_plumes.py").write_text(PLUMES)
    monkeypatch.syspath_prepend(str(d))
    return "bench_test_plumes"


def _grid(**kw) -> GridSpec:
    kw.setdefault("algos", ("gradient", "isam2"))
    kw.setdefault("sensors", ("mox",))
    kw.setdefault("trials", 2)
    kw.setdefault("time_limit_s", 3.0)
    return GridSpec(**kw)


def _measured_out(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in WALL_TIME_KEYS}


def _cells_without_timing(summary: dict) -> dict:
    timing = ("decision_ms_median", "decision_ms_p99_max")
    return {
        name: {k: v for k, v in c.items() if k not in timing}
        for name, c in summary["cells"].items()
    }


# ---- running ---------------------------------------------------------------------------------
# Five short trials, two worker processes and three plots: about 12 s on an idle 2-core
# machine, over 300 s on a loaded one (measured); nothing here depends on how long it takes.
@pytest.mark.timeout(900)
def test_grid_in_local_processes_writes_every_output(tmp_path):
    setup = prepare_grid(_grid(seed=3))
    jobs = setup.jobs()
    # first in this process: the workers, forked after it, start with what it loaded (the
    # URDF's collision meshes) instead of loading it again each
    here = run_job(jobs[0])
    result = run_grid(setup, tmp_path, workers=2)
    assert [(t["algo"], t["seed"]) for t in result.trials] == [(j.algo, j.seed) for j in jobs]
    assert result.n_run == 4 and result.n_reused == 0 and result.n_crashed == 0
    assert set(result.summary["cells"]) == {"gradient/mox", "isam2/mox"}
    names = {p.name for p in result.paths}
    assert {
        "trials.jsonl",
        "results.json",
        "results.csv",
        "summary.md",
        "success_rate.png",
        "time_to_declare.png",
        "first_pass.png",
    } <= names
    data = json.loads((tmp_path / "results.json").read_text())
    assert len(data["trials"]) == 4 and data["summary"]["trials_per_cell"] == 2
    assert all(t["scenario"] == "default" and t["time_limit_s"] == 3.0 for t in data["trials"])
    header = (tmp_path / "results.csv").read_text().splitlines()[0].split(",")
    assert "declared_success" in header and "first_pass_s" in header and "bank" not in header
    # the same trial in a worker process and here gives the same row, up to measured times
    assert _measured_out(here) == _measured_out(result.trials[0])


@pytest.mark.timeout(240)
def test_grid_on_a_local_dask_cluster():
    distributed = pytest.importorskip("distributed")
    jobs = prepare_grid(_grid(trials=1)).jobs()
    seen = []
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        trials = run_jobs(
            jobs, scheduler=cluster.scheduler_address, on_row=lambda i, r: seen.append(i)
        )
    assert [(t["algo"], t["seed"]) for t in trials] == [(j.algo, j.seed) for j in jobs]
    assert sorted(seen) == [0, 1]
    assert all(not bench.is_crash(t) for t in trials)


def test_unreachable_scheduler():
    with pytest.raises(ConfigError, match="Dask scheduler"):
        run_jobs(prepare_grid(_grid(trials=1)).jobs()[:1], scheduler="tcp://127.0.0.1:9")


def test_algo_list_comes_from_the_trial(monkeypatch):
    import argparse

    from oio_slam import trial

    args = argparse.Namespace(
        algos=None,
        sensors=None,
        trials=1,
        seed=0,
        scenario=None,
        plume=None,
        rl_model=None,
        time_limit=None,
        task="seek",
    )
    assert bench.grid_from_args(args).algos == trial.ALGOS
    monkeypatch.setattr(trial, "ALGOS", (*trial.ALGOS, "newpolicy"))
    assert bench.grid_from_args(args).algos[-1] == "newpolicy"
    assert bench.parse_names("algos", "newpolicy, gradient") == ("newpolicy", "gradient")


# ---- written as each trial finishes; --resume ------------------------------------------------
class _Stop(KeyboardInterrupt):
    pass


def test_interrupted_grid_resumes_without_redoing_finished_trials(tmp_path, monkeypatch):
    setup = prepare_grid(_grid(algos=("gradient",), sensors=("mox", "ec"), trials=3))
    clean = run_grid(setup, tmp_path / "clean", workers=1)

    def stop_after(k):
        def progress(done, total):
            if done >= k:
                raise _Stop

        return progress

    out = tmp_path / "resumed"
    with pytest.raises(_Stop):
        run_grid(setup, out, workers=1, progress=stop_after(3))
    assert len(RowLog(out / "trials.jsonl").read()) == 3
    assert not (out / "results.json").exists()
    with pytest.raises(ConfigError, match="--resume"):  # a fresh grid will not overwrite it
        run_grid(setup, out, workers=1)

    ran = []
    real_run_job = bench.run_job
    monkeypatch.setattr(bench, "run_job", lambda spec: ran.append(spec) or real_run_job(spec))
    result = run_grid(setup, out, workers=1, resume=True)
    assert result.n_reused == 3 and result.n_run == 3 and len(ran) == 3
    assert {bench.spec_key(s) for s in ran}.isdisjoint(
        {bench.row_key(r) for r in RowLog(out / "trials.jsonl").read()[:3]}
    )
    assert len((out / "trials.jsonl").read_text().splitlines()) == 6
    assert [_measured_out(t) for t in result.trials] == [_measured_out(t) for t in clean.trials]
    assert _cells_without_timing(result.summary) == _cells_without_timing(clean.summary)
    # everything finished: a second resume runs nothing
    assert run_grid(setup, out, workers=1, resume=True).n_run == 0


def test_resume_reruns_a_cut_short_row_and_a_crashed_one(tmp_path):
    setup = prepare_grid(_grid(algos=("gradient",), trials=3))
    jobs = setup.jobs()
    log = RowLog(tmp_path / "trials.jsonl")
    log.append(run_job(jobs[0]))
    log.append(crash_row(jobs[1], "RuntimeError: out of memory"))
    with log.path.open("a") as f:  # the process died while writing the third row
        f.write(json.dumps(run_job(jobs[2]))[:40])
    result = run_grid(setup, tmp_path, workers=1, resume=True)
    assert result.n_reused == 1 and result.n_run == 2 and result.n_crashed == 0
    assert result.n_dropped == 1
    assert [t["seed"] for t in result.trials] == [0, 1, 2]


def test_resume_matches_on_the_time_limit(tmp_path):
    run_grid(prepare_grid(_grid(algos=("gradient",), trials=1)), tmp_path, workers=1)
    longer_grid = prepare_grid(_grid(algos=("gradient",), trials=1, time_limit_s=4.0))
    longer = run_grid(longer_grid, tmp_path, workers=1, resume=True)
    assert longer.n_run == 1 and longer.trials[0]["time_limit_s"] == 4.0


# ---- inputs checked before anything runs -----------------------------------------------------
BAD_KEY_TOML = """
name = "typo"
[protocol]
time_limt_s = 60.0
"""


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--scenario", "stilair"], "no built-in scenario 'stilair'"),
        (["--scenario", "{bad_toml}"], "unknown key(s) ['time_limt_s']"),
        (["--plume", "no_such_plume_module:factory"], "cannot import plume module"),
        (["--plume", "{plumes}:missing"], "has no callable 'missing'"),
        (["--plume", "{plumes}:nan_plume"], "NaN"),
        (["--plume", "{plumes}:negative_plume"], "negative"),
        (["--plume", "{plumes}:wrong_shape"], "shape"),
        (["--trials", "0"], "--trials must be an integer >= 1"),
        (["--seed", "-1"], "--seed must be an integer >= 0"),
        (["--workers", "0"], "--workers must be >= 1"),
        (["--time-limit", "-3"], "--time-limit must be a positive"),
    ],
)
def test_bad_grid_input_is_one_line_and_spawns_nothing(
    argv, message, tmp_path, plumes, monkeypatch, capsys
):
    bad_toml = tmp_path / "typo.toml"
    bad_toml.write_text(BAD_KEY_TOML)
    argv = [a.format(bad_toml=bad_toml, plumes=plumes) for a in argv]
    spawned = []
    monkeypatch.setattr(bench, "run_jobs", lambda *a, **k: spawned.append(a))
    out = tmp_path / "grid"
    code = main(["bench", "--out", str(out), "--workers", "1", "--time-limit", "3", *argv])
    err = capsys.readouterr().err.strip()
    assert code == 1 and spawned == [] and not out.exists()
    assert len(err.splitlines()) == 1 and message in err, err


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--task", "explore"], "invalid choice: 'explore'"),
        (["--trials", "many"], "invalid int value: 'many'"),
        (["--algos", "gradient,gradeint"], "unknown algos gradeint; choose from isam2,"),
        (["--algos", "gradient,gradient"], "names one twice"),
        (["--sensors", "pid"], "unknown sensors pid; choose from mox,ec"),
    ],
)
def test_bench_usage_errors_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench", *argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err.splitlines()[-1]


def test_help_lists_every_packaged_scenario_and_the_grid_options(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name in bench.packaged_scenarios():
        assert name in text
    assert {"stillair", "steadywide"} <= set(bench.packaged_scenarios())
    for option in ("--plume", "--seed", "--task", "--resume", "--time-limit", "--scheduler"):
        assert option in text


# ---- crashed trials --------------------------------------------------------------------------
def test_crash_rows_carry_every_summary_key():
    setup = prepare_grid(_grid(algos=("isam2",), trials=1))
    spec = setup.jobs()[0]
    real = run_job(spec)
    crashed = crash_row(spec, "RuntimeError: boom")
    assert list(crashed) == list(bench.row_keys())
    assert set(crashed) == set(real)
    assert crashed["declared_success"] is False and crashed["declared_position_m"] is None
    assert crashed["time_limit_s"] == 3.0 and crashed["success_radius_m"] == 0.10


def test_a_grid_with_crashed_trials_exits_non_zero_and_keeps_their_rows(tmp_path, plumes, capsys):
    out = tmp_path / "grid"
    code = main(
        [
            "bench",
            "--out",
            str(out),
            "--workers",
            "1",
            "--time-limit",
            "3",
            "--trials",
            "2",
            "--algos",
            "gradient",
            "--sensors",
            "mox",
            "--plume",
            f"{plumes}:odd_seeds_crash",
        ]
    )
    err = capsys.readouterr().err
    assert code == 1 and "1 of 2 trials crashed" in err
    trials = json.loads((out / "results.json").read_text())["trials"]
    assert [bench.is_crash(t) for t in trials] == [False, True]
    assert "no recording for this seed" in trials[1]["reason"]
    assert "## Crashed trials" in (out / "summary.md").read_text()


def test_a_dead_worker_process_is_a_clean_error(tmp_path, plumes):
    plume = f"{plumes}:worker_dies_on_seed_1"
    setup = prepare_grid(_grid(algos=("gradient",), trials=2, plume=plume))
    with pytest.raises(OioSlamError, match="worker process died.*--resume"):
        run_grid(setup, tmp_path, workers=2)
    assert not (tmp_path / "results.json").exists()


# ---- the report ------------------------------------------------------------------------------
def test_wilson_interval():
    assert wilson_interval(0, 0) is None
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(1.959964**2 / (20 + 1.959964**2))
    lo, hi = wilson_interval(20, 20)
    assert hi == 1.0 and lo == pytest.approx(20 / (20 + 1.959964**2))
    lo, hi = wilson_interval(10, 20)
    assert (lo, hi) == pytest.approx((0.2993, 0.7007), abs=1e-4)
    assert lo + hi == pytest.approx(1.0)


def _row(spec, **kw) -> dict:
    row = crash_row(spec, "")
    row.update(
        reason="time limit reached",
        n_steps=3,
        path_length_m=1.0,
        decision_ms_median=1.0,
        decision_ms_p99=2.0,
    )
    row.update(kw)
    return row


def _synthetic_trials(setup):
    g = [j for j in setup.jobs() if j.algo == "gradient"]
    e = [j for j in setup.jobs() if j.algo == "isam2"]
    return [
        _row(
            g[0],
            declared=True,
            declared_s=10.0,
            declared_error_m=0.05,
            declared_success=True,
            success=True,
            first_pass_s=8.0,
            time_to_localize_s=8.0,
            path_length_m=2.0,
            decision_ms_median=1.0,
            decision_ms_p99=5.0,
        ),
        _row(
            g[1],
            declared=True,
            declared_s=20.0,
            declared_error_m=0.07,
            declared_success=True,
            success=True,
            first_pass_s=12.0,
            time_to_localize_s=12.0,
            path_length_m=4.0,
            decision_ms_median=3.0,
            decision_ms_p99=9.0,
        ),
        _row(g[2], declared=True, declared_s=30.0, declared_error_m=0.40, false_declaration=True),
        _row(g[3], success=True, first_pass_s=40.0, time_to_localize_s=40.0),
        _row(e[0]),
        _row(e[1]),
        _row(e[2]),
        crash_row(e[3], "RuntimeError: boom"),
    ]


def test_a_mapping_grid_runs_map_trials_and_reports_ospa():
    setup = prepare_grid(_grid(trials=2, scenario="pair", task="map"))
    jobs = setup.jobs()
    assert {j.task for j in jobs} == {"map"}
    seek = prepare_grid(_grid(trials=2, scenario="pair")).jobs()
    # a mapping trial is not the seek trial of the same seed (--resume tells them apart)
    assert {bench.spec_key(j) for j in jobs}.isdisjoint({bench.spec_key(j) for j in seek})
    rows = [
        _row(j, ospa_m=o, cardinality_error=c)
        for j, o, c in zip(jobs, (0.05, 0.15, 0.2, 0.1), (0, -1, -2, 1), strict=True)
    ]
    assert [r["task"] for r in rows] == ["map"] * 4
    assert {bench.row_key(r) for r in rows} == {bench.spec_key(j) for j in jobs}
    summary = summarise(rows, setup)
    assert summary["task"] == "map"
    assert summary["cells"]["gradient/mox"]["ospa_median_m"] == pytest.approx(0.1)
    assert summary["cells"]["isam2/mox"]["cardinality_error_mean"] == pytest.approx(-0.5)
    md = bench.summary_markdown(rows, summary)
    assert "| gradient | mox | 2 | 0.100 | -0.50 |" in md
    assert "| isam2 | mox | 2 | 0.150 | -0.50 |" in md


def test_cell_report_counts_declarations_and_first_passes():
    setup = prepare_grid(_grid(trials=4, time_limit_s=None))
    summary = summarise(_synthetic_trials(setup), setup)
    c = summary["cells"]["gradient/mox"]
    assert c["n"] == 4 and c["declared_success_n"] == 2 and c["declared_n"] == 3
    assert c["declared_success_rate"] == 0.5
    assert c["declared_success_ci95"] == pytest.approx(list(wilson_interval(2, 4)))
    assert c["false_declarations"] == 1 and c["false_declaration_rate"] == 0.25
    assert c["declare_time_mean_s"] == 15.0 and c["declare_time_median_s"] == 15.0
    assert c["declare_time_std_s"] == pytest.approx(math.sqrt(50.0))
    assert c["declared_error_median_m"] == 0.07
    assert c["first_pass_success_rate"] == 0.75 and c["first_pass_time_mean_s"] == 20.0
    assert c["path_length_median_m"] == 1.5
    assert c["decision_ms_median"] == 1.0 and c["decision_ms_p99_max"] == 9.0
    assert c["paper_time_mean_s"] == PAPER_RESULTS[("gradient", "mox")][0]
    e = summary["cells"]["isam2/mox"]
    assert e["n"] == 4 and e["n_crashed"] == 1 and e["declared_success_rate"] == 0.0
    assert e["declare_time_mean_s"] is None and e["paper_time_mean_s"] is None
    assert summary["n_crashed"] == 1 and summary["trials_per_cell"] == 4


def test_the_report_names_its_scenario_and_shows_the_paper_only_for_its_setup(
    tmp_path, monkeypatch
):
    titles = []

    def capture(fig, *a, **k):
        for ax in fig.axes:
            titles.append(ax.get_title())
            legend = ax.get_legend()
            if legend is not None:  # legends sit right of the axes, off the data
                box = legend.get_window_extent(fig.canvas.get_renderer())
                assert box.x0 >= ax.get_window_extent().x1

    import matplotlib.figure

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", capture)
    reports = {}
    for scenario in ("default", "stillair"):
        setup = prepare_grid(_grid(trials=4, scenario=scenario, time_limit_s=None))
        trials = _synthetic_trials(setup)
        bench.write_outputs(tmp_path / scenario, trials, summarise(trials, setup))
        reports[scenario] = (tmp_path / scenario / "summary.md").read_text()
    default, stillair = reports["default"], reports["stillair"]
    assert default.splitlines()[0] != stillair.splitlines()[0]
    title = stillair.splitlines()[0]
    assert "scenario stillair" in title and "n = 4 per cell" in title
    assert "0.15..0.42 m" in stillair and "0.02, 0, 0" in stillair  # its own placement and wind
    assert "paper first pass" in default.splitlines()[4] and "24.6 +- 4.1" in default
    assert "paper first pass" not in stillair and "24.6 +- 4.1" not in stillair
    assert "real arm" in default and "real arm" not in stillair
    assert "50% [15, 85]" in default  # 2 of 4 declared successes with their Wilson interval
    assert len(titles) == 6 and len(set(titles)) == 6
    assert all("n = 4 per cell" in t for t in titles)
    assert sum("scenario stillair" in t for t in titles) == 3


def test_the_paper_is_not_compared_with_another_time_limit():
    assert prepare_grid(_grid(time_limit_s=None)).paper_applies
    assert not prepare_grid(_grid(time_limit_s=3.0)).paper_applies
    assert not prepare_grid(_grid(time_limit_s=None, scenario="wide")).paper_applies


def test_the_report_names_an_external_plume(tmp_path, plumes):
    setup = prepare_grid(_grid(trials=4, plume=f"{plumes}:blob"))
    assert not setup.paper_applies
    trials = _synthetic_trials(setup)
    summary = summarise(trials, setup)
    text = bench.summary_markdown(trials, summary)
    assert f"external plume {plumes}:blob" in text.splitlines()[0]
    assert summary["cells"]["gradient/mox"]["paper_time_mean_s"] is None


def test_old_import_path_re_exports_the_grid():
    import oio_slam.app.bench as new
    import oio_slam.control.bench as old

    assert old.__all__ == new.__all__
    assert all(getattr(old, name) is getattr(new, name) for name in new.__all__)


def test_a_trial_that_cannot_start_is_a_row_not_a_crash():
    from dataclasses import replace

    spec = prepare_grid(_grid(trials=1)).jobs()[0]
    row = run_job(replace(spec, plume="no_such_plume_module:factory"))
    assert bench.is_crash(row) and "cannot import" in row["reason"]


def test_a_shuffled_grid_runs_the_ablation_and_keys_it_apart():
    plain = prepare_grid(_grid(trials=1)).jobs()
    shuffled = prepare_grid(_grid(trials=1, shuffle_readings=True)).jobs()
    assert len(plain) == len(shuffled)
    for p, s in zip(plain, shuffled, strict=True):
        assert s.loop == {"shuffle_readings": True} and s.trial == p
        assert bench.spec_key(p) != bench.spec_key(s)
        row = crash_row(s, "")
        assert row["shuffle_readings"] is True and row["algo"] == p.algo
        assert bench.row_key(row) == bench.spec_key(s)
    assert crash_row(plain[0], "")["shuffle_readings"] is False
