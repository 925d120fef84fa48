"""`oio-slam bench`: the grid runner, local processes and a Dask cluster started here."""

from __future__ import annotations

import json

import pytest

from oio_slam.app.bench import PAPER_RESULTS, make_jobs, run_jobs, summarise, write_outputs
from oio_slam.errors import ConfigError


def _jobs():
    jobs = make_jobs(["gradient", "isam2"], ["mox"], 2, seed0=3)
    return [type(j)(j.algo, j.sensor, j.seed, time_limit_s=20.0) for j in jobs]


def test_grid_in_local_processes_writes_every_output(tmp_path):
    jobs = _jobs()
    trials = run_jobs(jobs, workers=2)
    assert [(t["algo"], t["seed"]) for t in trials] == [(j.algo, j.seed) for j in jobs]
    summary = summarise(trials)
    assert set(summary["cells"]) == {"gradient/mox", "isam2/mox"}
    assert summary["cells"]["gradient/mox"]["paper_time_mean_s"] == PAPER_RESULTS[("gradient", "mox")][0]
    paths = write_outputs(tmp_path, trials, summary)
    names = {p.name for p in paths}
    assert {"results.json", "results.csv", "summary.md", "time_to_localize.png", "success_rate.png"} <= names
    data = json.loads((tmp_path / "results.json").read_text())
    assert len(data["trials"]) == 4 and "summary" in data
    assert "paper" in (tmp_path / "summary.md").read_text()
    # the same trial in a worker process and here gives the same result
    from oio_slam.app.bench import run_job

    here = run_job(jobs[0])
    wall = ("wall_s", "decision_ms_median", "decision_ms_p99")  # measured, not simulated
    assert {k: v for k, v in here.items() if k not in wall} == {
        k: v for k, v in trials[0].items() if k not in wall}


@pytest.mark.timeout(240)
def test_grid_on_a_local_dask_cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        jobs = _jobs()[:2]
        trials = run_jobs(jobs, scheduler=cluster.scheduler_address)
    assert [(t["algo"], t["seed"]) for t in trials] == [(j.algo, j.seed) for j in jobs]
    assert all("reason" in t and not t["reason"].startswith("crashed") for t in trials)


def test_unreachable_scheduler_and_bad_trial_count():
    with pytest.raises(ConfigError, match="Dask scheduler"):
        run_jobs(_jobs()[:1], scheduler="tcp://127.0.0.1:9")
    with pytest.raises(ConfigError):
        make_jobs(["gradient"], ["mox"], 0)


def test_a_crashing_trial_is_a_row_not_a_crash():
    from oio_slam.app.bench import TrialJob, run_job

    row = run_job(TrialJob("gradient", "mox", 0, plume="loop_plumes_missing:factory"))
    assert row["success"] is False and row["reason"]


def test_old_import_path_re_exports_the_grid():
    import oio_slam.app.bench as new
    import oio_slam.control.bench as old

    assert old.__all__ == new.__all__
    assert all(getattr(old, name) is getattr(new, name) for name in new.__all__)
