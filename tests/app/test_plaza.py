"""Plaza range-only SLAM: the contract keys, the learnt range scale, loaders and bad input."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from oio_slam.app.plaza import PlazaConfig, run_plaza
from oio_slam.errors import ConfigError, LogError
from oio_slam.io.plaza import load_plaza

KEYS = {"dataset", "n_poses", "n_ranges", "landmark_rmse_m", "ate_m", "wall_s"}


@pytest.fixture(scope="module")
def plaza2():
    return run_plaza("Plaza2")


def test_plaza2_learns_the_range_scale(plaza2):
    assert set(plaza2) >= KEYS
    assert plaza2["dataset"] == "Plaza2"
    assert plaza2["n_poses"] == 4091 and plaza2["n_ranges"] == 1816
    assert plaza2["landmark_rmse_m"] < 0.12
    assert plaza2["ate_m"] < 0.5
    assert 1.05 < plaza2["range_scale"] < 1.09
    assert 0.4 < plaza2["range_sigma_m"] < 0.7
    assert set(plaza2["per_beacon"]) == {0, 1, 5, 6}


def test_without_the_scale_the_landmarks_are_biased(plaza2):
    fixed = run_plaza("Plaza2", PlazaConfig(learn_scale=False))
    assert fixed["landmark_rmse_m"] > 4 * plaza2["landmark_rmse_m"]
    assert fixed["range_scale"] == pytest.approx(1.0, abs=1e-6)


def test_text_files_load_like_the_mat():
    mat = load_plaza("Plaza2")
    txt = load_plaza(gtsam.findExampleDataFile("Plaza2_DR.txt"))
    np.testing.assert_allclose(txt.dr, mat.dr, rtol=1e-9)
    np.testing.assert_allclose(txt.td, mat.td, rtol=1e-9)
    assert txt.gt is not None and txt.name == "Plaza2"


def test_missing_and_malformed_inputs(tmp_path):
    with pytest.raises(LogError):
        load_plaza("Plaza9")
    with pytest.raises(LogError):
        load_plaza(str(tmp_path / "nothere_.mat"))
    bad = tmp_path / "X_DR.txt"
    bad.write_text("1 2\n3 4\n")
    (tmp_path / "X_TD.txt").write_text("1 2 3 4\n")
    with pytest.raises(LogError):
        load_plaza(str(bad))
    with pytest.raises(ConfigError):
        PlazaConfig(range_sigma_m=0.0)


def test_the_command_refuses_previous_with_a_kernel(capsys):
    from oio_slam.cli import main

    assert main(["dataset", "plaza", "Plaza2", "--previous", "--robust", "huber"]) != 0
    assert "--previous" in capsys.readouterr().err
