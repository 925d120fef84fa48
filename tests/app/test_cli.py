"""The `oio-slam` parser and `run`'s user-facing behaviour: light parser, usage errors, -v,
--config, outputs checked first, --range-calibration, --source-at, RL training notice."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from oio_slam.cli import build_parser, main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "trial.toml"
HEAVY = ("gtsam", "rerun", "scipy.stats", "pinocchio")


def _py(*code_args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *code_args], capture_output=True, text=True, timeout=120)


def test_building_the_parser_imports_no_heavy_stack():
    r = _py(
        "-c",
        "import sys, oio_slam.cli as c; c.build_parser(); "
        f"print([m for m in {HEAVY!r} if m in sys.modules])",
    )
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stderr


@pytest.mark.parametrize(
    "argv, rc",
    [
        (["--help"], 0),
        (["--version"], 0),
        (["run", "--help"], 0),
        (["run", "--algo", "nope"], 2),
        (["replay"], 2),
    ],
)
def test_help_version_and_usage_errors_import_no_heavy_stack(argv, rc):
    code = (
        "import sys, oio_slam.cli as c\n"
        "try:\n    c.main(sys.argv[1:])\nexcept SystemExit as e:\n"
        f"    print([m for m in {HEAVY!r} if m in sys.modules], file=sys.stderr)\n"
        "    raise\n"
    )
    r = _py("-c", code, *argv)
    assert r.returncode == rc
    assert r.stderr.strip().splitlines()[-1] == "[]"


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--seed", "-1"],
        ["run", "--seed", "x"],
        ["train", "--seed", "-1"],
        ["hw", "sim", "--seed", "-1"],
    ],
)
def test_a_bad_seed_is_a_usage_error_without_traceback(argv):
    """(bench checks its own seed and trial count: one line, exit 1; tests/app/test_bench.py)"""
    r = _py("-m", "oio_slam.cli", *argv)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "must be an integer" in r.stderr.strip().splitlines()[-1]


def test_verbose_works_before_and_after_the_subcommand():
    p = build_parser()
    assert p.parse_args(["run"]).verbose == 0
    assert p.parse_args(["-v", "run"]).verbose == 1
    assert p.parse_args(["run", "-v"]).verbose == 1
    assert p.parse_args(["replay", "x.mcap", "-vv"]).verbose == 2
    assert p.parse_args(["log", "info", "x.mcap", "-v"]).verbose == 1


def test_replay_has_no_viewer_flags_it_would_ignore():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["replay", "x.mcap", "--spawn"])


def _summary(tmp_path, *argv: str, name: str = "s.json") -> dict:
    out = tmp_path / name
    assert main(["run", *argv, "--json", str(out)]) == 0
    return json.loads(out.read_text())


def _same(a: dict, b: dict) -> bool:
    from oio_slam.app.trial import WALL_TIME_KEYS

    return {k: v for k, v in a.items() if k not in WALL_TIME_KEYS} == {
        k: v for k, v in b.items() if k not in WALL_TIME_KEYS
    }


def test_run_with_the_example_config_is_the_default_trial_and_a_file_value_changes_it(tmp_path):
    plain = _summary(tmp_path, "--seed", "1", "--time-limit", "6", name="a.json")
    with_file = _summary(
        tmp_path, "--config", str(EXAMPLE), "--seed", "1", "--time-limit", "6", name="b.json"
    )
    assert _same(plain, with_file)
    faster = tmp_path / "fast.toml"
    faster.write_text(EXAMPLE.read_text().replace("[loop]\n", "[loop]\nsensing_period_s = 0.5\n"))
    fast = _summary(
        tmp_path, "--config", str(faster), "--seed", "1", "--time-limit", "6", name="c.json"
    )
    assert fast["n_steps"] == 2 * plain["n_steps"]


def test_a_bad_config_is_one_line_exit_1(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[estimator.isam2]\nwindow = 3\n")
    assert main(["run", "--config", str(bad)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.toml [estimator]" in err[0] and "window_s" in err[0]


def test_outputs_are_checked_before_the_trial(tmp_path, capsys):
    log = tmp_path / "logs" / "t.mcap"
    (tmp_path / "taken").mkdir()
    assert (
        main(["run", "--time-limit", "2", "--log", str(log), "--json", str(tmp_path / "taken")])
        == 1
    )
    err = capsys.readouterr().err
    assert "taken is a folder" in err and "Traceback" not in err
    assert not log.exists()  # refused before the trial ran: no partial output
    # missing folders are created, for every output alike
    js = tmp_path / "a" / "b" / "s.json"
    assert main(["run", "--time-limit", "2", "--log", str(log), "--json", str(js)]) == 0
    assert log.is_file() and js.is_file()


def test_a_nan_mid_trial_is_exit_1_one_line_and_the_partial_log_is_kept(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    log = tmp_path / "nan.mcap"
    rc = main(
        [
            "run",
            "--algo",
            "gradient",
            "--plume",
            "test_trial:nan_at_33",
            "--log",
            str(log),
            "--time-limit",
            "10",
        ]
    )
    assert rc == 1
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln]
    assert len(err) == 1 and "NaN" in err[0]
    from oio_slam.io import TrialLogReader

    r = TrialLogReader(log)
    assert 1 <= len(list(r.joint_states())) <= 4 and r.summary.get("aborted") is True


def _calibration(tmp_path) -> Path:
    """The packaged MOX calibration with a larger sigma: a different range model."""
    text = (resources.files("oio_slam") / "data" / "calibration" / "mox.toml").read_text()
    lines = [("sigma_db = 14.0" if ln.startswith("sigma_db") else ln) for ln in text.splitlines()]
    p = tmp_path / "room_mox.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_range_calibration_is_used_named_in_the_summary_and_logged(tmp_path, capsys):
    cal = _calibration(tmp_path)
    log = tmp_path / "t.mcap"
    default = _summary(tmp_path, "--seed", "2", "--time-limit", "5", name="d.json")
    mine = _summary(
        tmp_path,
        "--seed",
        "2",
        "--time-limit",
        "5",
        "--range-calibration",
        str(cal),
        "--log",
        str(log),
        name="m.json",
    )
    assert default["range_calibration"] == "oio_slam/data/calibration/mox.toml"
    assert mine["range_calibration"] == str(cal)  # the stages it reaches: test_pipeline.py
    from oio_slam.io import TrialLogReader

    reader = TrialLogReader(log)
    assert reader.metadata["range_calibration"] == str(cal)
    assert main(["run", "--range-calibration", str(tmp_path / "nope.toml")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.toml" in err[0]


@pytest.mark.timeout(60)
def test_hardware_run_is_scored_with_source_at_and_uses_the_range_calibration(tmp_path):
    from oio_slam.testing.harness import simulated_hardware
    from oio_slam.types import SensorSample

    t0 = time.monotonic()
    state = {"last": 0.0, "k": 0}

    def samples():  # a board streaming MOX at 10 Hz in clean air
        now = time.monotonic() - t0
        out = []
        while state["last"] + 0.1 <= now:
            state["last"] += 0.1
            out.append(SensorSample(state["last"], state["k"] % 2, "mox", 2.40, 24.0, 45.0))
            state["k"] += 1
        return out

    cal = _calibration(tmp_path)
    with simulated_hardware(sample_source=samples, transport="oiosim") as hw:
        s = _summary(
            tmp_path,
            "--arm",
            hw.arm_url,
            "--nose",
            hw.nose_url,
            "--time-limit",
            "3",
            "--algo",
            "gradient",
            "--source-at",
            "0.1,-0.27,0.17",
            "--range-calibration",
            str(cal),
        )
    assert s["range_calibration"] == str(cal)
    assert s["source_m"] == [0.1, -0.27, 0.17]
    assert s["final_distance_m"] is not None and s["final_distance_m"] > 0.05
    assert s["path_length_m"] is not None and s["oracle_time_s"] is None


def test_source_at_must_be_three_numbers():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--source-at", "1,2"])
    assert build_parser().parse_args(["run", "--source-at", "1,2,-3.5"]).source_at == (
        1.0,
        2.0,
        -3.5,
    )


def test_rl_says_it_trains_before_the_trial(caplog, monkeypatch):
    from oio_slam.app import pipeline
    from oio_slam.config import TrialConfig, TrialSpec
    from oio_slam.kinematics import ArmModel

    monkeypatch.setattr(pipeline, "_RL_CACHE", {})
    with caplog.at_level(logging.INFO, logger="oio_slam.app.pipeline"):
        pipe = pipeline.build_pipeline(TrialConfig(trial=TrialSpec(algo="rl")), ArmModel.default())
    notes = [r.getMessage() for r in caplog.records if "training Expected SARSA" in r.getMessage()]
    assert len(notes) == 1 and "about 5 s" in notes[0]
    assert pipe.estimator is None and pipe.policy is not None
    assert np.isfinite(pipe.policy.q).all()


def _z1_config(tmp_path: Path, **trial: str) -> Path:
    from oio_slam.kinematics.model import example_robot_data_path

    urdf = example_robot_data_path("z1_description/urdf/z1.urdf")
    extra = "".join(f"{k} = {v}\n" for k, v in trial.items())
    p = tmp_path / "z1.toml"
    p.write_text(
        f'[trial]\nurdf = "{urdf}"\n{extra}'
        '[arm]\nee_frame = "link06"\nlocked_q = { jointGripper = 0.0 }\n'
        'facing_joint = "joint1"\n'
        "ee_t_sensor_m = [[0.0, 0.015, 0.05], [0.0, -0.015, 0.05]]\n"
    )
    return p


def test_run_another_example_robot_data_arm_from_its_urdf_and_replay_it(tmp_path):
    cfg = _z1_config(tmp_path, algo='"isam2"')
    log = tmp_path / "z1.mcap"
    s = _summary(tmp_path, "--config", str(cfg), "--time-limit", "10", "--log", str(log))
    assert s["n_steps"] == 10 and s["path_length_m"] > 0.01  # the Z1 (6 joints) moved
    # from the Z1's home most first targets fold the arm onto itself: the safety checks refuse
    # them, the seeker hears of each refusal and moves on to targets that are allowed
    assert 1 <= s["safety_refusals"] < s["n_steps"]
    from oio_slam.io import TrialLogReader

    reader = TrialLogReader(log)
    assert reader.config["arm"]["ee_frame"] == "link06"
    assert len(next(iter(reader.joint_states())).q_rad) == 6
    out = tmp_path / "r.json"
    assert main(["replay", str(log), "--json", str(out)]) == 0  # the log names its arm
    assert json.loads(out.read_text())["n_poses"] == 10


def test_arm_table_errors(tmp_path, capsys):
    from oio_slam.app.pipeline import build_arm_model, load_trial_config
    from oio_slam.config import TrialConfig

    bad = tmp_path / "bad.toml"
    bad.write_text('[arm]\nee_frame = "tip"\n')
    with pytest.raises(Exception, match="need a URDF"):
        load_trial_config(bad)
    cfg = _z1_config(tmp_path)
    cfg.write_text(cfg.read_text().replace('ee_frame = "link06"\n', ""))
    with pytest.raises(Exception, match="ee_frame"):
        load_trial_config(cfg)
    assert (
        main(["run", "--urdf", str(tmp_path / "none.urdf"), "--config", str(_z1_config(tmp_path))])
        == 1
    )
    assert "none.urdf" in capsys.readouterr().err
    # the SO-101 with other sensor mounts: they reach the estimator's model
    so = build_arm_model(
        TrialConfig(arm={"ee_t_sensor_m": [[0.0, 0.02, 0.09], [0.0, -0.02, 0.09]]})
    )
    assert np.allclose(so.ee_T_sensor[0].translation(), [0.0, 0.02, 0.09])
