"""`--collision-meshes` on `oio-slam run` and `oio-slam view`: the recording draws the URDF's
collision meshes (the ones the safety checks use) beside the visual ones."""

from __future__ import annotations

import pytest

from oio_slam.cli import main

chunk = pytest.importorskip("rerun.chunk")


def _entities(path) -> set[str]:
    return {c.entity_path for c in chunk.RrdReader(path).stream()}


@pytest.mark.timeout(240)
def test_run_and_view_draw_the_collision_meshes_when_asked(tmp_path, capsys):
    log, rrd = tmp_path / "t.mcap", tmp_path / "run.rrd"
    argv = ["run", "--algo", "gradient", "--time-limit", "2", "--log", str(log)]
    assert main([*argv, "--rrd", str(rrd), "--collision-meshes"]) == 0
    assert any("/collision_geometries/" in e for e in _entities(rrd))
    plain, both = tmp_path / "plain.rrd", tmp_path / "both.rrd"
    assert main(["view", str(log), "--rrd", str(plain)]) == 0
    assert main(["view", str(log), "--rrd", str(both), "--collision-meshes"]) == 0
    assert not any("collision" in e for e in _entities(plain))
    assert any("/collision_geometries/" in e for e in _entities(both))
    capsys.readouterr()
    assert main(["view", str(log), "--rrd", str(plain), "--no-meshes", "--collision-meshes"]) == 1
    assert "drop --no-meshes" in capsys.readouterr().err
