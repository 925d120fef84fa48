"""`oio-slam run`, `replay`, `bench`: contracts of docs/contracts.md."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from oio_slam.cli import main

from .test_trial import CONTRACT

CONTRACT_KEYS = set(CONTRACT)


def _run_json(tmp_path, *args):
    out = tmp_path / "s.json"
    rc = main(["run", *args, "--json", str(out)])
    assert rc == 0
    return json.loads(out.read_text())


def test_run_writes_the_contract_summary_and_a_seed_reproduces_it(tmp_path):
    a = _run_json(tmp_path, "--seed", "4", "--time-limit", "30")
    assert set(a) >= CONTRACT_KEYS
    assert a["algo"] == "isam2" and a["sensor"] == "mox" and a["seed"] == 4
    assert a["time_limit_s"] == 30.0 and a["success_radius_m"] == 0.10
    assert isinstance(a["success"], bool)
    if a["success"]:
        assert 0 < a["time_to_localize_s"] <= 30 and a["first_pass_s"] == a["time_to_localize_s"]
    if not a["declared"]:
        assert (
            a["declared_s"] is None and a["declared_error_m"] is None and not a["declared_success"]
        )
    assert a["range_calibration"] == "oio_slam/data/calibration/mox.toml"
    assert a["oracle_time_s"] is not None and 10 < a["oracle_time_s"] < 30
    # the same seed again, now also logging: recording must not perturb the trial
    b = _run_json(tmp_path, "--seed", "4", "--time-limit", "30", "--log", str(tmp_path / "b.mcap"))
    from oio_slam.trial import WALL_TIME_KEYS

    for key in WALL_TIME_KEYS:
        a.pop(key), b.pop(key)
    assert a == b


@pytest.mark.parametrize("algo,sensor", [("gradient", "ec"), ("beliefmap", "mox"), ("ekf", "ec")])
def test_run_other_policies(tmp_path, algo, sensor):
    s = _run_json(tmp_path, "--algo", algo, "--sensor", sensor, "--seed", "2", "--time-limit", "25")
    assert s["algo"] == algo and s["sensor"] == sensor
    assert s["n_steps"] >= 1
    if algo in ("gradient", "beliefmap"):
        assert s["landmark_error_m"] is None


def test_run_with_an_external_plume(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(
        str(Path(__file__).resolve().parent.parent / "control")
    )  # loop_plumes
    s = _run_json(
        tmp_path, "--plume", "loop_plumes:far_blob", "--time-limit", "30", "--algo", "gradient"
    )
    assert s["n_steps"] >= 1


def test_clean_errors_exit_1_with_one_line(capsys):
    assert main(["run", "--arm", "serial:///dev/nonexistent"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--nose" in err[0]
    assert main(["run", "--plume", "no_such_module_xyz:factory"]) == 1
    assert "no_such_module_xyz" in capsys.readouterr().err
    assert main(["run", "--scenario", "/nonexistent.toml"]) == 1
    capsys.readouterr()
    assert main(["run", "--success-radius", "-0.1"]) == 1
    assert "success_radius_m" in capsys.readouterr().err


def test_success_radius_override_runs_the_full_time(tmp_path):
    """A 1 mm radius (what scripts/nees_sim.py uses) never scores success, so the trial runs
    to its time limit; the summary reports the radius used."""
    s = _run_json(tmp_path, "--seed", "0", "--time-limit", "12", "--success-radius", "0.001")
    assert s["success_radius_m"] == 0.001 and s["success"] is False
    assert s["n_steps"] >= 11


def test_run_task_map_through_a_plume_world(tmp_path, capsys):
    s = _run_json(
        tmp_path,
        "--task",
        "map",
        "--algo",
        "sweep",
        "--plume",
        "oio_slam.sim.world:trio",
        "--time-limit",
        "5",
        "--target-strength",
        "-12",
    )
    assert set(s) >= CONTRACT_KEYS and s["task"] == "map" and s["n_steps"] == 5
    assert s["cardinality_error"] == len(s["map"]) - 3 and 0.0 <= s["ospa_m"] <= 0.2
    # the terminal summary of a mapping trial names its score
    printed = capsys.readouterr().out
    assert f"OSPA {s['ospa_m']:.3f} m, {len(s['map'])} landmark(s)" in printed
    assert f"cardinality error {s['cardinality_error']}" in printed
    from oio_slam.app.run import format_summary

    seek = format_summary({**s, "task": "seek", "safety_refusals": 3})
    assert "OSPA" not in seek and "safety refusals    3 target(s) refused" in seek


def test_bad_usage_exits_2():
    r = subprocess.run(
        [sys.executable, "-m", "oio_slam.cli", "run", "--algo", "nope"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "invalid choice" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "oio_slam.cli", "run", "--task", "nope"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "invalid choice" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "oio_slam.cli", "bench", "--algos", "isam2,zzz"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2


@pytest.mark.parametrize("argv", [["run", "--algo", "pfste"]])
def test_what_the_contract_names_as_not_implemented_is_a_usage_error(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert "usage: oio-slam" in capsys.readouterr().err


def test_a_closed_output_pipe_ends_the_command_quietly():
    # as `oio-slam log info LOG | head -1`: the reader goes away before the output is written
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "oio_slam.cli",
            "log",
            "info",
            "data/trial_isam2_ec_wide_seed3.mcap",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 141
    assert "Traceback" not in err and "BrokenPipeError" not in err


def test_log_replay_reproduces_the_online_estimates_exactly(tmp_path):
    from oio_slam.app.replay import replay
    from oio_slam.io import TrialLogReader

    log = tmp_path / "t.mcap"
    s = _run_json(
        tmp_path, "--seed", "1", "--time-limit", "25", "--scenario", "wide", "--log", str(log)
    )
    reader = TrialLogReader(log)
    online = list(reader.banks())
    assert len(online) == s["n_steps"]
    res = replay(reader, "isam2")
    banks = res.banks
    assert len(banks) == len(online)
    n_landmarks = 0
    for a, b in zip(online, banks, strict=True):
        assert len(a.landmarks) == len(b.landmarks)
        for la, lb in zip(a.landmarks, b.landmarks, strict=True):
            n_landmarks += 1
            np.testing.assert_array_equal(la.position_m, lb.position_m)
            np.testing.assert_array_equal(la.covariance_m2, lb.covariance_m2)
    assert reader.summary["seed"] == 1
    # every command says which phase of the active seeker chose it, and what it expected
    phases = {c.phase for c in reader.commands()}
    assert phases and phases <= {"localise", "refine", "dwell", "approach", "declare", "sweep"}
    assert any(c.expected_gain is not None and c.expected_gain > 0 for c in reader.commands())
    # replay CLI: JSON contract, TUM export, batch and EKF
    for est in ("isam2", "batch", "ekf"):
        out = tmp_path / f"r_{est}.json"
        tum = tmp_path / f"{est}.tum"
        assert (
            main(["replay", str(log), "--estimator", est, "--json", str(out), "--tum", str(tum)])
            == 0
        )
        r = json.loads(out.read_text())
        assert {"estimator", "landmarks", "landmark_error_m", "n_poses", "wall_s"} <= set(r)
        assert r["n_poses"] == s["n_steps"]
        rows = [ln for ln in tum.read_text().splitlines() if not ln.startswith("#")]
        assert len(rows) == s["n_steps"] and len(rows[0].split()) == 8


def test_replay_with_sensor_lag_compensation_reproduces_the_online_run(tmp_path):
    from oio_slam.app.replay import replay
    from oio_slam.io import TrialLogReader

    log = tmp_path / "lag.mcap"
    s = _run_json(
        tmp_path,
        "--seed",
        "3",
        "--time-limit",
        "30",
        "--scenario",
        "stillair",
        "--sensor-lag-steps",
        "2",
        "--log",
        str(log),
    )
    reader = TrialLogReader(log)
    online = list(reader.banks())
    res = replay(reader, "isam2")
    traj, banks = res.trajectory, res.banks
    assert len(traj) == s["n_steps"] - 2  # the last two actions' poses await their readings
    for a, b in zip(online, banks, strict=True):
        assert [lm.position_m.tolist() for lm in a.landmarks] == [
            lm.position_m.tolist() for lm in b.landmarks
        ]


def test_replay_of_a_truncated_log_reads_what_it_can(tmp_path, capsys):
    log = tmp_path / "t.mcap"
    s = _run_json(
        tmp_path, "--seed", "1", "--time-limit", "40", "--scenario", "wide", "--log", str(log)
    )
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "r.json"
    assert main(["replay", str(cut), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert s["n_steps"] // 3 < r["n_poses"] < s["n_steps"]
    fixed = tmp_path / "fixed.mcap"
    assert main(["log", "recover", str(cut), str(fixed)]) == 0
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 1
    assert "missing.mcap" in capsys.readouterr().err
