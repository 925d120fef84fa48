"""`oio-slam replay`: the chosen estimator's outputs (TUM beside the truth, rerun banks), bad
joint states dropped and counted, several logs with --out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from oio_slam.app.replay import (
    ReplayOptions,
    replay,
    replay_log,
    replay_many,
    truth_tum_path,
)
from oio_slam.cli import main
from oio_slam.errors import ConfigError
from oio_slam.io import TrialLogReader, TrialLogWriter
from oio_slam.io.tum import read_tum
from oio_slam.types import JointState, SensorSample

DATA = Path(__file__).resolve().parents[2] / "data"


@pytest.fixture(scope="module")
def trial_log(tmp_path_factory):
    """A simulated trial long enough for a landmark (the first comes at 16 s), logged."""
    d = tmp_path_factory.mktemp("replay")
    log, out = d / "t.mcap", d / "t.json"
    assert (
        main(
            [
                "run",
                "--seed",
                "0",
                "--scenario",
                "stillair",
                "--time-limit",
                "30",
                "--log",
                str(log),
                "--json",
                str(out),
            ]
        )
        == 0
    )
    s = json.loads(out.read_text())
    assert s["n_landmarks"] >= 1
    return log, s


def _rows(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]


def test_tum_is_the_chosen_estimators_trajectory_with_the_truth_beside_it(trial_log, tmp_path):
    log, s = trial_log
    trajectories = {}
    for est in ("isam2", "batch", "ekf"):
        tum = tmp_path / f"{est}.tum"
        assert main(["replay", str(log), "--estimator", est, "--tum", str(tum)]) == 0
        assert len(_rows(tum)) == s["n_steps"]
        trajectories[est] = tum.read_bytes()
        truth = truth_tum_path(tum)
        assert truth.name == f"{est}.truth.tum" and len(_rows(truth)) == s["n_steps"]
    assert len(set(trajectories.values())) == 3  # three estimators, three trajectories
    # the EKF estimates no pose: its trajectory is the forward kinematics it conditions on
    reader = TrialLogReader(log)
    t_ekf, _ = read_tum(tmp_path / "ekf.tum")
    _, poses_true = read_tum(tmp_path / "ekf.truth.tum")
    t_js = np.array([js.t_s for js in reader.joint_states()])
    np.testing.assert_allclose(t_ekf, t_js)
    # estimates and truth are the same trajectory to within encoder drift (millimetres)
    for est in ("isam2", "batch", "ekf"):
        _, poses = read_tum(tmp_path / f"{est}.tum")
        err = np.linalg.norm(
            np.array([p[:3, 3] - q[:3, 3] for p, q in zip(poses, poses_true, strict=True)]), axis=1
        )
        assert err.max() < 0.03, est


def test_landmarks_csv_holds_the_chosen_estimators_banks(trial_log, tmp_path):
    from oio_slam.io.tum import read_landmarks_csv

    log, s = trial_log
    csv = tmp_path / "lm.csv"
    assert main(["replay", str(log), "--estimator", "isam2", "--landmarks", str(csv)]) == 0
    rows = read_landmarks_csv(csv)
    assert rows.size and s["n_landmarks"] >= 1
    last = rows[(rows["t_s"] == rows["t_s"].max()) & (rows["rank"] == 0)]
    assert last.size == 1
    out = tmp_path / "r.json"
    assert main(["replay", str(log), "--estimator", "isam2", "--json", str(out)]) == 0
    replayed = json.loads(out.read_text())["landmarks"][0]
    np.testing.assert_allclose([last["x"][0], last["y"][0], last["z"][0]], replayed["position_m"])
    assert (
        main(["replay", str(log), str(log), "--out", str(tmp_path / "o"), "--landmarks", str(csv)])
        == 1
    )


def test_tum_without_truth_in_the_log_writes_only_the_estimate(tmp_path):
    tum = tmp_path / "e.tum"
    assert (
        main(["replay", str(DATA / "trial_isam2_mox_default_seed0.mcap"), "--tum", str(tum)]) == 0
    )
    assert tum.is_file() and not truth_tum_path(tum).exists()


def test_rrd_draws_the_chosen_estimators_banks(trial_log, tmp_path, monkeypatch):
    from oio_slam.viz import TrialViz

    log, _ = trial_log
    drawn = []
    monkeypatch.setattr(TrialViz, "log_bank", lambda self, bank, k=None: drawn.append((k, bank)))
    reader = TrialLogReader(log)
    batch = replay(reader, "batch")
    rrd = tmp_path / "b.rrd"
    assert main(["replay", str(log), "--estimator", "batch", "--rrd", str(rrd)]) == 0
    assert rrd.stat().st_size > 10_000
    assert len(drawn) == 1  # batch solves once, for the whole trial
    k, bank = drawn[0]
    assert k == len(batch.steps) - 1
    assert [lm.position_m.tolist() for lm in bank.landmarks] == [
        lm.position_m.tolist() for lm in batch.banks[-1].landmarks
    ]
    online_last = list(reader.banks())[-1]
    assert [lm.position_m.tolist() for lm in bank.landmarks] != [
        lm.position_m.tolist() for lm in online_last.landmarks
    ]


def _copy_with_bad_joint_states(src: Path, dst: Path, at: int) -> int:
    """src's raw records into dst with a NaN and a too-short joint state inserted before the
    at-th joint state. Returns how many were inserted."""
    r = TrialLogReader(src)
    w = TrialLogWriter(dst, metadata=r.metadata.get("trial", {}) or {"oio_slam_version": "0"})
    w.write_config(r.config)
    w.write_truth(r.truth.sources_m, r.truth.plume)
    k = 0
    for e in r.records():
        v = e.value
        if isinstance(v, JointState):
            if k == at:
                q = np.array(v.q_rad, dtype=float)
                q[2] = np.nan
                w.write_joint_state(JointState(v.t_s - 1e-3, q))
                w.write_joint_state(JointState(v.t_s - 1e-3, q[:3] * 0))
            w.write_joint_state(v)
            k += 1
        elif isinstance(v, SensorSample):
            w.write_sensor_sample(v)
    w.close()
    return 2


def test_a_nan_or_short_joint_state_is_dropped_and_counted_not_an_abort(trial_log, tmp_path):
    log, s = trial_log
    bad = tmp_path / "bad.mcap"
    n = _copy_with_bad_joint_states(log, bad, at=5)
    clean = replay_log(log, ReplayOptions())
    got = replay_log(bad, ReplayOptions())
    assert got["dropped_joint_states"] == n and "dropped_joint_states" not in clean
    assert got["n_poses"] == clean["n_poses"] == s["n_steps"]
    assert got["landmarks"] == clean["landmarks"]


def test_several_logs_with_out_one_json_each_and_a_table_bad_ones_skipped(
    trial_log, tmp_path, capsys
):
    log, _ = trial_log
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a log")
    out = tmp_path / "replays"
    sample = DATA / "trial_isam2_mox_default_seed0.mcap"
    rc = main(["replay", str(log), str(junk), str(sample), "--out", str(out)])
    assert rc == 1  # something was skipped
    err = [
        ln for ln in capsys.readouterr().err.splitlines() if "skipped" in ln and "oio-slam" in ln
    ]
    assert len(err) == 1 and "junk.mcap" in err[0]
    assert sorted(p.name for p in out.iterdir()) == [
        "replay.md",
        "t.json",
        "trial_isam2_mox_default_seed0.json",
    ]
    one = json.loads((out / "t.json").read_text())
    assert one == {**one, "estimator": "isam2", "log": str(log)}
    table = (out / "replay.md").read_text()
    assert "junk.mcap" in table and "unreadable" in table and str(sample) in table
    assert main(["replay", str(log), str(sample), "--json", str(tmp_path / "x.json")]) == 1
    assert "--out" in capsys.readouterr().err


SAMPLES = sorted(DATA.glob("trial_isam2_*.mcap"))


def _jsons(out: Path) -> dict[str, dict]:
    """The replay JSONs of a directory without their wall times."""
    return {
        p.name: {k: v for k, v in json.loads(p.read_text()).items() if k != "wall_s"}
        for p in sorted(out.glob("*.json"))
    }


def test_several_logs_in_worker_processes_equal_the_sequential_replay(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a log")
    logs = [*SAMPLES, junk]
    one, two = tmp_path / "one", tmp_path / "two"
    opts = ReplayOptions(estimator="batch")
    seen: list[tuple[int, int]] = []
    r1, p1 = replay_many(logs, opts, one, workers=1)
    r2, p2 = replay_many(logs, opts, two, workers=2, progress=lambda d, n: seen.append((d, n)))
    assert len(r1) == len(SAMPLES) == len(r2) and len(p1) == len(p2) == 1
    assert "junk.mcap" in p2[0]
    assert _jsons(one) == _jsons(two) and len(_jsons(two)) == len(SAMPLES)
    assert [r["log"] for r in r2] == [str(p) for p in SAMPLES]  # log order, not finish order
    assert seen[0] == (0, len(logs)) and seen[-1] == (len(logs), len(logs))
    assert (two / "replay.md").read_text() == (one / "replay.md").read_text()


def test_several_logs_on_a_dask_scheduler(tmp_path):
    import distributed

    logs = SAMPLES[:2]
    local, out = tmp_path / "local", tmp_path / "dask"
    opts = ReplayOptions(estimator="ekf")
    replay_many(logs, opts, local, workers=1)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster:
        results, problems = replay_many(logs, opts, out, scheduler=cluster.scheduler_address)
    assert not problems and len(results) == 2
    assert _jsons(out) == _jsons(local)


def test_replay_many_refuses_logs_that_would_share_a_json(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    logs = [tmp_path / "a" / "t.mcap", tmp_path / "b" / "t.mcap"]
    with pytest.raises(ConfigError, match="overwrite"):
        replay_many(logs, ReplayOptions(), tmp_path / "o")
    with pytest.raises(ConfigError, match="workers"):
        replay_many(SAMPLES, ReplayOptions(), tmp_path / "o", workers=0)


def test_the_log_keeps_the_trial_files_tables_and_a_replay_runs_them(tmp_path):
    from oio_slam.app.replay import log_trial_config
    from oio_slam.config import TrialConfig

    trial = tmp_path / "trial.toml"
    trial.write_text(
        '[estimator.rssi]\nresidual_model = "ar1"\n'
        '[nose]\nread_mode = "all"\n'
        "[policy]\nprobe = false\n"
    )
    log = tmp_path / "t.mcap"
    argv = ["run", "--seed", "1", "--time-limit", "3", "--config", str(trial), "--log", str(log)]
    assert main(argv) == 0
    logged = TrialLogReader(log).config
    assert logged["estimator"] == {"rssi": {"residual_model": "ar1"}}
    assert logged["nose"] == {"read_mode": "all"}
    assert logged["policy"] == {"probe": False}
    assert "frontend" not in logged  # empty tables are not written
    assert logged["seed"] == 1  # the trial's fields stay at the top level
    reader = TrialLogReader(log)
    config = log_trial_config(reader)
    assert config.estimator["rssi"]["residual_model"] == "ar1"
    assert dict(config.frontend) == {}
    own = TrialConfig(estimator={"rssi": {"residual_model": "inflated"}})
    config = log_trial_config(reader, stages=own)
    assert config.estimator["rssi"]["residual_model"] == "inflated"
    # the replay runs what the trial ran: the AR(1) residual model reaches the estimator
    res = replay(reader, "isam2")
    assert res.estimator.config.rssi.residual_model == "ar1"
