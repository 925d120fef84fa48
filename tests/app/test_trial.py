"""oio_slam.app.trial: the trial summary (one key list), simulated trials, world errors."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from oio_slam.app.loop import Declaration, TrialOutcome
from oio_slam.app.trial import TrialSummary, run_sim_trial, summary_dict
from oio_slam.config import TrialSpec
from oio_slam.errors import PlumeError

#: The trial summary keys of the JSON contract (every one always present).
CONTRACT = (
    "algo",
    "sensor",
    "seed",
    "success",
    "time_to_localize_s",
    "time_limit_s",
    "success_radius_m",
    "final_distance_m",
    "landmark_error_m",
    "landmark_sigma_m",
    "n_steps",
    "wall_s",
    "oracle_time_s",
    "first_pass_s",
    "declared",
    "declared_s",
    "declared_position_m",
    "declared_error_m",
    "declared_sigma_m",
    "declared_success",
    "declared_source_index",
    "false_declaration",
    "path_length_m",
    "decision_ms_median",
    "decision_ms_p99",
    "first_landmark_s",
    "range_calibration",
    "bank",
    "ospa_m",
    "cardinality_error",
    "map",
    "task",
    "safety_refusals",
)


def _outcome(**kw) -> TrialOutcome:
    base = dict(
        success=False,
        time_to_localize_s=None,
        final_distance_m=0.3,
        landmark_error_m=None,
        landmark_sigma_m=None,
        n_steps=4,
        wall_s=0.1,
        reason="time limit reached",
    )
    base.update(kw)
    return TrialOutcome(**base)


def test_the_summary_holds_every_contract_key_and_is_json():
    assert set(CONTRACT) <= set(TrialSummary.keys())
    s = summary_dict(
        TrialSpec(seed=3),
        _outcome(),
        time_limit_s=60.0,
        success_radius_m=0.1,
        oracle_s=None,
        extra={"range_calibration": "oio_slam/data/calibration/mox.toml"},
    )
    assert tuple(s) == TrialSummary.keys()
    assert s["declared"] is False and s["declared_s"] is None and s["bank"] == []
    assert s["range_calibration"] == "oio_slam/data/calibration/mox.toml"
    assert json.loads(TrialSummary(**s).to_json()) == s


def test_a_declaration_is_scored_in_the_summary_and_nan_becomes_null():
    d = Declaration(12.0, np.array([0.1, 0.2, 0.3]), np.eye(3) * 1e-4, 0.05, 0.04, 0, True)
    s = summary_dict(
        TrialSpec(),
        _outcome(
            declaration=d,
            time_to_localize_s=9.0,
            success=True,
            landmark_error_m=float("nan"),
            decision_ms=(1.0, 3.0),
        ),
        time_limit_s=60.0,
        success_radius_m=0.1,
        oracle_s=float("inf"),
    )
    assert s["declared"] and s["declared_success"] and not s["false_declaration"]
    assert s["declared_position_m"] == [0.1, 0.2, 0.3] and s["declared_sigma_m"] == pytest.approx(
        0.01
    )
    assert s["first_pass_s"] == s["time_to_localize_s"] == 9.0
    assert s["landmark_error_m"] is None and s["oracle_time_s"] is None
    assert s["decision_ms_median"] == 2.0
    json.dumps(s, allow_nan=False)


def test_a_crash_row_has_every_key():
    row = TrialSummary.crashed("gradient", "ec", 4, "crashed: PlumeError: boom").to_dict()
    assert set(CONTRACT) <= set(row)
    assert (row["algo"], row["sensor"], row["seed"], row["success"], row["declared"]) == (
        "gradient",
        "ec",
        4,
        False,
        False,
    )
    assert row["reason"] == "crashed: PlumeError: boom" and row["n_steps"] == 0


class NanMidway:
    """A blob that returns NaN from t = 33 s on (pre-roll is 30 s: NaN three seconds in)."""

    def __init__(self, t_nan_s: float) -> None:
        self.sources_m = np.array([[0.1, -0.27, 0.17]])
        self.t_nan_s = t_nan_s

    def concentration(self, t_s, points_m):
        c = np.exp(-np.sum((np.asarray(points_m) - self.sources_m[0]) ** 2, axis=1) / 0.01)
        return c * np.nan if t_s >= self.t_nan_s else c


def nan_at_33(seed):
    return NanMidway(33.0)


def nan_at_10(seed):  # during the 30 s pre-roll
    return NanMidway(10.0)


@pytest.mark.parametrize("factory", ["nan_at_10", "nan_at_33"])
def test_a_nan_from_the_plume_is_an_error_at_preroll_and_mid_trial(factory):
    with pytest.raises(PlumeError, match="NaN"):
        run_sim_trial(TrialSpec(algo="gradient", plume=f"{__name__}:{factory}", time_limit_s=10.0))


class FarBlob(NanMidway):
    """A source 2 m from the base: beyond the SO-101's reach."""

    def __init__(self) -> None:
        super().__init__(float("inf"))
        self.sources_m = np.array([[2.0, 0.0, 0.1]])


def far_blob(seed):
    return FarBlob()


def test_an_unreachable_source_is_reported_before_the_trial(caplog):
    with caplog.at_level(logging.WARNING, logger="oio_slam.app.trial"):
        s = run_sim_trial(
            TrialSpec(algo="gradient", plume=f"{__name__}:far_blob", time_limit_s=2.0)
        )
    msg = [r.getMessage() for r in caplog.records if "out of the sensors' reach" in r.getMessage()]
    assert len(msg) == 1 and "[2.0, 0.0, 0.1]" in msg[0]
    assert s["oracle_time_s"] is None


def _bank(*positions, strengths=None):
    from oio_slam.types import Landmark, LandmarkBank

    strengths = strengths or [-10.0] * len(positions)
    return LandmarkBank(
        5.0,
        tuple(
            Landmark(j, np.asarray(p, float), np.eye(3) * 1e-4, a, 12, rank=j)
            for j, (p, a) in enumerate(zip(positions, strengths, strict=True))
        ),
    )


def test_the_mapping_keys_score_the_final_bank_with_ospa():
    from oio_slam.app.trial import map_dict

    sources = np.array([[0.2, -0.2, 0.15], [0.3, 0.0, 0.12]])
    bank = _bank([0.2, -0.2, 0.25])  # 10 cm from the first source, the second missed
    d = map_dict("map", bank, sources)
    assert d["ospa_m"] == pytest.approx(np.sqrt((0.1**2 + 0.2**2) / 2.0))
    assert d["cardinality_error"] == -1
    assert d["map"] == [
        {
            "position_m": [0.2, -0.2, 0.25],
            "covariance_m2": (np.eye(3) * 1e-4).tolist(),
            "strength": -10.0,
            "rank": 0,
        }
    ]
    assert map_dict("map", None, sources) == {"ospa_m": 0.2, "cardinality_error": -2, "map": []}
    assert map_dict("map", bank, None)["ospa_m"] is None  # no ground truth: the map alone
    nothing = {"ospa_m": None, "cardinality_error": None, "map": None}
    assert map_dict("seek", bank, sources) == nothing
    s = summary_dict(
        TrialSpec(task="map"),
        _outcome(final_bank=bank),
        time_limit_s=120.0,
        success_radius_m=0.1,
        oracle_s=None,
        sources_m=sources,
    )
    assert s["task"] == "map" and s["cardinality_error"] == -1 and len(s["map"]) == 1


def test_the_bank_carries_p_target_from_the_strengths():
    from oio_slam.app.trial import bank_json

    bank = _bank([0.2, -0.2, 0.15], [0.3, 0.0, 0.12], strengths=[-14.0, -8.0])
    rows = bank_json(bank)
    p = [r["p_target"] for r in rows]
    assert sum(p) == pytest.approx(1.0) and p[1] > 0.8  # 6 dB stronger: most likely the target
    assert [r["rank"] for r in rows] == [0, 1]  # the estimator's rank is kept
    stated = [r["p_target"] for r in bank_json(bank, target_strength_db=-14.0)]
    assert stated[0] > 0.8
    s = summary_dict(
        TrialSpec(target_strength_db=-14.0),
        _outcome(final_bank=bank),
        time_limit_s=60.0,
        success_radius_m=0.1,
        oracle_s=None,
    )
    assert [r["p_target"] for r in s["bank"]] == stated


def test_a_mapping_trial_runs_to_its_time_limit_and_is_scored_against_every_source():
    s = run_sim_trial(
        TrialSpec(algo="gradient", scenario="pair", seed=1, task="map", time_limit_s=6.0)
    )
    assert s["task"] == "map" and s["reason"] == "time limit reached"
    assert not s["declared"] and s["n_steps"] == 6
    assert 0.0 <= s["ospa_m"] <= 0.2
    assert s["cardinality_error"] == len(s["map"]) - 2
    seek = run_sim_trial(TrialSpec(algo="gradient", scenario="pair", seed=1, time_limit_s=3.0))
    assert (seek["ospa_m"], seek["cardinality_error"], seek["map"]) == (None, None, None)


def test_p_target_takes_each_landmarks_own_strength_sigma():
    import dataclasses

    from oio_slam.app.trial import bank_json

    bank = _bank([0.2, -0.2, 0.15], [0.3, 0.0, 0.12], strengths=[-14.0, -11.0])
    loose = bank_json(bank)  # no sigmas given: 3 dB each
    assert [r["strength_sigma_db"] for r in loose] == [None, None]
    sure = dataclasses.replace(
        bank,
        landmarks=tuple(dataclasses.replace(lm, strength_sigma_db=0.5) for lm in bank.landmarks),
    )
    tight = bank_json(sure)
    assert [r["strength_sigma_db"] for r in tight] == [0.5, 0.5]
    # 3 dB apart: 0.76 for the stronger with 3 dB sigmas, near certain with 0.5 dB ones
    assert 0.6 < loose[1]["p_target"] < 0.9 and tight[1]["p_target"] > 0.99


def test_a_trial_file_nose_table_reads_both_sensors_in_every_action():
    from oio_slam.config import TrialConfig

    spec = TrialSpec(algo="sweep", seed=2, time_limit_s=6.0)
    seen = {"alternate": [], "all": []}
    for mode, records in seen.items():
        cfg = TrialConfig(trial=spec, nose={"read_mode": mode})
        run_sim_trial(cfg, on_step=records.append)
    for mode, records in seen.items():
        for rec in records[1:]:  # the first action's samples arrive with the second
            ids = sorted({s.sensor_id for s in rec.samples})
            assert ids == ([0, 1] if mode == "all" else [(rec.k - 1) % 2]), (mode, rec.k)
    # one observation per sensor per action once the frontend's baseline is in
    last = seen["all"][-1]
    assert sorted(o.sensor_id for o in last.observations) == [0, 1]
