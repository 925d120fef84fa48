"""The recorded-plume world: playback through the PlumeModel protocol, bad files, the sample."""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.errors import PlumeError
from oio_slam.sim import recorded
from oio_slam.sim.loader import load_plume_factory
from oio_slam.sim.recorded import RecordedPlume

AXES = {
    "x_m": np.array([0.0, 0.1, 0.3]),
    "y_m": np.array([-0.2, 0.0, 0.2, 0.4]),
    "z_m": np.array([0.0, 0.25]),
}
T = np.array([0.0, 1.0, 3.0])


def _linear(t, x, y, z):
    return 1.0 + 2.0 * x + 3.0 * y + 4.0 * z + 0.5 * t


def _write(path, **over):
    gt, gx, gy, gz = np.meshgrid(T, AXES["x_m"], AXES["y_m"], AXES["z_m"], indexing="ij")
    arrays = dict(
        t_s=T, c_ppm=_linear(gt, gx, gy, gz), sources_m=np.array([[0.1, 0.0, 0.1]]), **AXES
    )
    arrays.update(over)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    np.savez(path, **arrays)
    return path


def test_trilinear_and_linear_in_time_are_exact_on_a_linear_field(tmp_path):
    plume = RecordedPlume.from_npz(_write(tmp_path / "p.npz"))
    rng = np.random.default_rng(0)
    pts = np.column_stack(
        [rng.uniform(0, 0.3, 50), rng.uniform(-0.2, 0.4, 50), rng.uniform(0, 0.25, 50)]
    )
    for t in (0.0, 0.4, 1.0, 2.2, 3.0):
        assert np.allclose(plume.concentration(t, pts), _linear(t, *pts.T), rtol=1e-12)
    assert plume.sources_m.shape == (1, 3)


def test_outside_the_grid_is_clean_air_and_time_modes(tmp_path):
    path = _write(tmp_path / "p.npz")
    plume = RecordedPlume.from_npz(path)
    out = plume.concentration(1.0, np.array([[0.5, 0.0, 0.1], [0.1, 0.0, -0.01]]))
    assert np.all(out == 0.0)
    p = np.array([[0.1, 0.0, 0.0]])
    nearest = RecordedPlume.from_npz(path, time_interp="nearest")
    assert nearest.concentration(2.2, p)[0] == pytest.approx(_linear(3.0, 0.1, 0.0, 0.0))
    assert nearest.concentration(1.9, p)[0] == pytest.approx(_linear(1.0, 0.1, 0.0, 0.0))
    assert plume.concentration(-5.0, p)[0] == pytest.approx(_linear(0.0, 0.1, 0.0, 0.0))
    hold = RecordedPlume.from_npz(path, after_end="hold")
    assert hold.concentration(10.0, p)[0] == pytest.approx(_linear(3.0, 0.1, 0.0, 0.0))
    loop = RecordedPlume.from_npz(path, after_end="loop")
    assert loop.concentration(4.0, p)[0] == pytest.approx(_linear(1.0, 0.1, 0.0, 0.0))
    with pytest.raises(PlumeError, match="past the recording"):
        RecordedPlume.from_npz(path, after_end="error").concentration(3.5, p)


@pytest.mark.parametrize(
    "over,match",
    [
        ({"c_ppm": None}, "lacks"),
        ({"t_s": np.array([0.0, 2.0, 1.0])}, "strictly increasing"),
        ({"x_m": np.array([0.0, 0.1])}, "shape"),
        ({"y_m": np.array([0.0, 0.0, 0.1, 0.2])}, "strictly increasing"),
        ({"c_ppm": -np.ones((3, 3, 4, 2))}, ">= 0"),
        ({"c_ppm": np.full((3, 3, 4, 2), np.nan)}, "finite"),
        ({"sources_m": np.zeros((2,))}, "sources_m"),
    ],
)
def test_bad_files_are_clear_errors(tmp_path, over, match):
    with pytest.raises(PlumeError, match=match):
        RecordedPlume.from_npz(_write(tmp_path / "bad.npz", **over))


def test_unreadable_and_missing_files(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(PlumeError, match="cannot read"):
        RecordedPlume.from_npz(junk)
    with pytest.raises(PlumeError, match="does not exist"):
        RecordedPlume.from_npz(tmp_path / "none.npz")


def test_packaged_sample_is_small_and_plays(monkeypatch):
    monkeypatch.delenv(recorded.ENV_VAR, raising=False)
    path = recorded.default_file()
    assert path.is_file() and path.stat().st_size < 300 * 1024
    plume = load_plume_factory("oio_slam.sim.recorded:factory", 0)
    src = plume.sources_m[0]
    near = src + np.array([[0.03, 0.0, 0.0], [0.08, 0.0, 0.0]])
    total = sum(float(plume.concentration(t, near).sum()) for t in np.arange(30.0, 60.0, 1.0))
    assert total > 0.0
    # seeds start at different places in the recording
    a = recorded.factory(1).t_offset_s
    b = recorded.factory(2).t_offset_s
    assert a != b and min(a, b) >= 0.0


def test_environment_variable_names_the_file(tmp_path, monkeypatch):
    monkeypatch.setenv(recorded.ENV_VAR, str(_write(tmp_path / "mine.npz")))
    plume = load_plume_factory("oio_slam.sim.recorded:factory", 0)
    assert np.allclose(plume.sources_m, [[0.1, 0.0, 0.1]])
    monkeypatch.setenv(recorded.ENV_VAR, str(tmp_path / "missing.npz"))
    with pytest.raises(PlumeError, match=recorded.ENV_VAR):
        load_plume_factory("oio_slam.sim.recorded:factory", 0)
