"""The coverage baseline: sweep, return to the strongest reading, declare there."""

from __future__ import annotations

import numpy as np
import pytest
from loop_plumes import SWEPT_DECOY, SWEPT_TARGET

from oio_slam.control.policy_base import PolicyInput, Workspace
from oio_slam.control.sweep import ExplorationSweep, SweepConfig, SweepPattern, SweepPolicy
from oio_slam.errors import ConfigError
from oio_slam.trial import TrialSpec, run_sim_trial
from oio_slam.types import Observation


def _trial(plume: str) -> dict:
    return run_sim_trial(TrialSpec(algo="sweep", seed=0, plume=plume))


def test_passing_by_the_source_is_a_first_pass_not_a_declaration():
    # clean air: the sweep passes within centimetres of the target, but it smelled nothing
    d = _trial("loop_plumes:zero_field")
    assert d["success"] and d["min_sensor_distance_m"] < 0.05
    assert not d["declared"] and not d["declared_success"]


def test_declares_where_the_odour_was_not_where_it_passed_by():
    # the odour peaks at a decoy; the scored target (passed by on the first lap) has none
    d = _trial("loop_plumes:decoy")
    assert d["success"]
    assert d["declared"] and not d["declared_success"] and d["false_declaration"]
    assert np.linalg.norm(np.array(d["declared_position_m"]) - SWEPT_DECOY) < 0.08


def test_returns_to_the_strongest_reading_and_declares_a_success():
    d = _trial("loop_plumes:swept_blob")
    assert d["declared_success"] and not d["false_declaration"]
    assert d["declared_s"] > SweepConfig().explore_s - 1.0  # declared only after the sweep
    assert np.linalg.norm(np.array(d["declared_position_m"]) - SWEPT_TARGET) < 0.10


def test_sweep_turns_at_the_far_limit_and_changes_lap():
    ws = Workspace(azimuth_min_rad=-1.0, azimuth_max_rad=1.0)
    sw = ExplorationSweep(SweepPattern(), ws)
    nose = np.array([0.3 * np.cos(-1.0), 0.3 * np.sin(-1.0), 0.14])
    sw.reset(nose)
    assert sw.direction > 0
    laps = []
    for k in range(40):
        target = sw.next_target(k, nose)
        nose = nose + 0.5 * (target - nose)  # a sluggish arm
        laps.append(sw.lap)
    assert max(laps) >= 2 and sw.direction in (1.0, -1.0)


def test_policy_without_readings_never_declares():
    p = SweepPolicy(SweepConfig(laps=1, explore_s=2.0))
    p.reset(np.array([0.2, -0.1, 0.2]), np.random.default_rng(0))
    sensors = np.array([[0.3, -0.1, 0.15], [0.3, -0.07, 0.15]])
    for k in range(30):
        obs = (Observation(float(k), k % 2, -60.0, 2.0, 0.5, False, 1.0),)
        cmd = p.act(PolicyInput(k, float(k), sensors[0], sensors, obs))
        assert not cmd.done


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError):
        SweepConfig(laps=0)
    with pytest.raises(ConfigError):
        SweepPattern(r_m=(0.3,), z_m=())
