"""Plaza range-only SLAM on synthetic logs where the truth is known: the range scale, the
range sigma, a bias per beacon, outliers under a robust kernel, ranges between two poses."""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.app.plaza import PlazaConfig, solve_plaza
from oio_slam.errors import ConfigError
from oio_slam.io.plaza import PlazaData

BEACONS = np.array([[0.0, -6.0, -4.0], [1.0, 8.0, -5.0], [5.0, 3.0, 9.0], [6.0, -7.0, 6.0]])
ODO = (0.01, 0.005, 0.001)


def synthetic(
    seed: int,
    *,
    scale: float = 1.0,
    bias: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0),
    sigma: float = 0.1,
    n_outliers: int = 0,
    dt: float = 0.2,
    speed: float = 1.0,
    n_steps: int = 900,
) -> tuple[PlazaData, np.ndarray]:
    """A robot looping around four beacons; each range at mid-step, r = scale d + bias + noise.
    Returns the data and the indices of the ranges given a +3..6 m outlier."""
    rng = np.random.default_rng(seed)
    # a loop of radius 20 +- 8 m around the beacons, run at constant speed
    phase = np.linspace(0.0, 2.0 * np.pi * n_steps * dt * speed / 130.0, 4 * n_steps + 1)
    rad = 20.0 + 8.0 * np.sin(3.0 * phase)
    path = np.c_[rad * np.cos(phase), rad * np.sin(phase)]
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(path, axis=0).T))]
    at = np.arange(n_steps + 1) * dt * speed
    xy = np.c_[np.interp(at, arc, path[:, 0]), np.interp(at, arc, path[:, 1])]
    head = np.unwrap(np.arctan2(*np.diff(xy, axis=0)[:, ::-1].T))
    head = np.r_[head, head[-1]]
    gt = np.c_[np.arange(n_steps + 1) * dt, xy, head]
    dist = np.hypot(*np.diff(xy, axis=0).T)
    turn = np.diff(head)
    dr = np.c_[
        gt[1:, 0],
        dist + rng.normal(0.0, 0.003, n_steps),
        turn + rng.normal(0.0, 0.0003, n_steps),
    ]
    rows = []
    for j, i in enumerate(range(0, n_steps - 1, 2)):
        b = j % 4
        px, py = 0.5 * (xy[i] + xy[i + 1])
        d = np.hypot(px - BEACONS[b, 1], py - BEACONS[b, 2])
        r = scale * d + bias[b] + rng.normal(0.0, sigma)
        rows.append([gt[i, 0] + 0.5 * dt, 2.0, BEACONS[b, 0], r])
    td = np.array(rows)
    out = rng.choice(len(td), size=n_outliers, replace=False)
    td[out, 3] += rng.uniform(3.0, 6.0, size=n_outliers)
    return PlazaData("synthetic", dr, td, gt, BEACONS.copy()), np.sort(out)


def test_the_scale_and_the_range_sigma_are_recovered():
    data, _ = synthetic(1, scale=1.06, sigma=0.1)
    res = solve_plaza(data, PlazaConfig(odo_sigmas=ODO))
    assert abs(res["range_scale"] - 1.06) < max(4 * res["range_scale_sd"], 1e-3)
    assert res["range_sigma_m"] == pytest.approx(0.1, rel=0.15)
    assert res["landmark_rmse_m"] < 0.1
    fixed = solve_plaza(data, PlazaConfig(odo_sigmas=ODO, learn_scale=False))
    assert fixed["range_scale"] == 1.0
    assert fixed["landmark_rmse_m"] > 5 * res["landmark_rmse_m"]


def test_a_bias_per_beacon_is_recovered():
    bias = (0.5, -0.4, 0.0, 0.3)
    data, _ = synthetic(2, scale=1.03, bias=bias, sigma=0.1)
    res = solve_plaza(data, PlazaConfig(odo_sigmas=ODO, beacon_bias=True))
    got = [res["range_bias_m"][int(b)] for b in BEACONS[:, 0]]
    np.testing.assert_allclose(got, bias, atol=0.1)
    assert res["range_scale"] == pytest.approx(1.03, abs=0.005)
    plain = solve_plaza(data, PlazaConfig(odo_sigmas=ODO))
    assert plain["landmark_rmse_m"] > 2 * res["landmark_rmse_m"]
    assert plain["range_sigma_m"] > 1.5 * res["range_sigma_m"]


@pytest.mark.parametrize("kernel", ["cauchy", "dcs"])
def test_the_robust_kernel_rejects_the_outliers(kernel):
    data, out = synthetic(3, scale=1.05, sigma=0.1, n_outliers=20)
    plain = solve_plaza(data, PlazaConfig(odo_sigmas=ODO))
    robust = solve_plaza(data, PlazaConfig(odo_sigmas=ODO, robust=kernel))
    rejected = set(robust["rejected"])
    assert set(out.tolist()) <= rejected
    assert len(rejected - set(out.tolist())) <= 3
    assert robust["landmark_rmse_m"] < 0.5 * plain["landmark_rmse_m"]
    assert abs(robust["range_scale"] - 1.05) < abs(plain["range_scale"] - 1.05)


def test_ranges_between_poses_are_placed_at_their_time():
    data, _ = synthetic(4, scale=1.0, sigma=0.05, dt=0.5, speed=2.0, n_steps=400)
    at_time = solve_plaza(data, PlazaConfig(odo_sigmas=ODO))
    on_pose = solve_plaza(data, PlazaConfig(odo_sigmas=ODO, interpolate=False))
    assert at_time["landmark_rmse_m"] < 0.5 * on_pose["landmark_rmse_m"]


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError):
        PlazaConfig(odo_sigmas=(0.1, 0.0, 0.01))
    with pytest.raises(ConfigError):
        PlazaConfig(robust="tukey")  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        PlazaConfig(range_sigma_m=-1.0)
