"""oio_slam.app.pipeline: one assembly for every path (calibration, stages, overrides)."""

from __future__ import annotations

from importlib import resources

import pytest

from oio_slam.app.pipeline import build_pipeline, load_calibration, range_calibration_name
from oio_slam.config import TrialConfig, TrialSpec
from oio_slam.errors import ConfigError
from oio_slam.kinematics import ArmModel
from oio_slam.types import SensorSample


@pytest.fixture(scope="module")
def arm():
    return ArmModel.default()


def _config(**kw) -> TrialConfig:
    tables = {k: kw.pop(k) for k in ("frontend", "estimator", "policy", "loop") if k in kw}
    return TrialConfig(trial=TrialSpec(**kw), **tables)


def test_packaged_calibration_by_scenario_and_kind():
    assert range_calibration_name("mox") == "oio_slam/data/calibration/mox.toml"
    assert range_calibration_name("ec", "stillair") in (
        "oio_slam/data/calibration/stillair_ec.toml",
        "oio_slam/data/calibration/ec.toml",
    )
    assert range_calibration_name("mox", None, "/x/room.toml") == "/x/room.toml"


@pytest.mark.parametrize(
    "algo, estimator", [("isam2", "isam2"), ("ekf", "ekf"), ("gradient", None), ("beliefmap", None)]
)
def test_each_policy_gets_the_estimator_it_steers_by(arm, algo, estimator):
    pipe = build_pipeline(_config(algo=algo), arm)
    assert (pipe.estimator is None) == (estimator is None)
    if estimator is not None:
        assert pipe.estimator.name == estimator
    assert pipe.policy is not None
    assert pipe.range_calibration == "oio_slam/data/calibration/mox.toml"


def test_replay_picks_the_estimator_and_builds_no_policy(arm):
    pipe = build_pipeline(_config(algo="gradient"), arm, estimator="batch", with_policy=False)
    assert pipe.estimator.name == "batch" and pipe.policy is None


def test_a_range_calibration_file_reaches_frontend_estimator_and_seeker(arm, tmp_path):
    text = (resources.files("oio_slam") / "data" / "calibration" / "mox.toml").read_text()
    p = tmp_path / "room.toml"
    p.write_text(
        "\n".join(
            "sigma_db = 14.0" if ln.startswith("sigma_db") else ln for ln in text.splitlines()
        )
        + "\n"
    )
    assert load_calibration("mox", path=p).sigma_db == 14.0
    pipe = build_pipeline(_config(range_calibration=str(p)), arm)
    assert pipe.range_calibration == str(p)
    assert pipe.frontend.config.rssi.sigma_db == 14.0
    assert pipe.estimator.config.rssi.sigma_db == 14.0
    assert pipe.policy.belief.likelihood.model.sigma_db == 14.0
    default = build_pipeline(_config(), arm)
    assert default.frontend.config.rssi.sigma_db != 14.0


def test_a_bad_calibration_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="missing.toml"):
        load_calibration("mox", path=tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[something_else]\n")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_calibration("mox", path=bad)


def test_config_tables_apply_over_what_trials_run(arm):
    base = build_pipeline(_config(), arm)
    pipe = build_pipeline(
        _config(
            estimator={"isam2": {"window_s": 4.0}},
            policy={"at_estimate_m": 0.02},
            frontend={"bout_method": "schmuker"},
        ),
        arm,
    )
    assert base.estimator.config.isam2.window_s == 10.0
    assert pipe.estimator.config.isam2.window_s == 4.0
    # the rest is still what trials run: the calibrated model and the trials' optimizer
    assert pipe.estimator.config.isam2.optimizer == "dogleg"
    assert pipe.estimator.config.rssi == base.estimator.config.rssi
    assert pipe.policy.config.at_estimate_m == 0.02
    assert pipe.policy.config.correlation_time_s == base.policy.config.correlation_time_s
    assert pipe.frontend.config.bout_method == "schmuker"
    with pytest.raises(ConfigError, match="window_s"):
        build_pipeline(_config(estimator={"isam2": {"window_s": -1.0}}), arm)


def test_observe_is_one_action_fed_then_flushed(arm):
    a = build_pipeline(_config(algo="gradient"), arm)
    b = build_pipeline(_config(algo="gradient"), arm)
    for k in range(30):
        samples = [
            SensorSample(0.1 * (10 * k + i), i % 2, "mox", 2.4 - 0.01 * (k > 20), 24.0, 45.0)
            for i in range(10)
        ]
        got = a.observe(samples)
        want = b.frontend.feed_many(samples) + b.frontend.flush()
        assert got == want
