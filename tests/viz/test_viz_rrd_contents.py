"""What a saved .rrd holds, read back with rerun's own reader: the trial timeline (no
log_time), visual meshes only unless collision meshes are asked for, the arm's joint
transforms and the landmark belief."""

from __future__ import annotations

import numpy as np
import pytest

from oio_slam.types import Landmark, LandmarkBank
from oio_slam.viz import TrialViz, VizConfig, so101_urdf_path

chunk = pytest.importorskip("rerun.chunk")


def _record(path, *, collision: bool) -> None:
    rng = np.random.default_rng(5)
    with TrialViz(VizConfig(rrd_path=str(path), collision_meshes=collision)) as v:
        v.log_arm(so101_urdf_path())
        for k in range(12):
            t = 0.5 * k
            v.log_step(k, t, rng.uniform(-1, 1, 5), rng.normal(size=(3, 3)) * 0.1)
            A = rng.normal(size=(3, 3)) * 0.01
            v.log_bank(
                LandmarkBank(t, (Landmark(0, np.array([0.3, 0.1, 0.05]), A @ A.T, 1.0, k),)), k
            )


def _contents(path) -> tuple[set[str], set[str], list[str]]:
    """(entity paths, timelines of the recording, the time panel's timeline)."""
    reader = chunk.RrdReader(path)
    entities: set[str] = set()
    timelines: set[str] = set()
    for c in reader.stream():
        entities.add(c.entity_path)
        timelines |= set(c.timeline_names)
    panel: list[str] = []
    for c in reader.stream(store=reader.blueprints()[0]):
        if c.entity_path == "/time_panel":
            rb = c.to_record_batch()
            col = [n for n in rb.schema.names if n.endswith(":timeline")]
            panel += [v for row in rb.column(col[0]).to_pylist() for v in (row or [])]
    return entities, timelines, panel


def test_rrd_opens_on_trial_time_with_visual_meshes_only(tmp_path):
    path = tmp_path / "vis.rrd"
    _record(path, collision=False)
    entities, timelines, panel = _contents(path)
    assert timelines == {"trial_time", "step"}  # no log_time / log_tick
    assert panel == ["trial_time"]
    assert any("/visual_geometries/" in e for e in entities)
    assert not any("collision" in e for e in entities)
    assert {
        f"/world/arm/joints/{j}" for j in ("shoulder_pan", "elbow_flex", "wrist_roll")
    } <= entities
    assert {"/world/landmarks", "/world/landmarks/centers", "/landmarks/sigma/j0"} <= entities

    both = tmp_path / "both.rrd"
    _record(both, collision=True)
    entities2, _, _ = _contents(both)
    assert any("/collision_geometries/" in e for e in entities2)
    # the SO-101's collision meshes are the visual ones again: about twice the size
    assert both.stat().st_size > 1.6 * path.stat().st_size


def test_the_viewing_copy_drops_collisions_and_keeps_mesh_paths(tmp_path):
    import xml.etree.ElementTree as ET

    from oio_slam.viz.trial_viz import _urdf_for_viewing

    (tmp_path / "meshes").mkdir()
    urdf = tmp_path / "r.urdf"
    urdf.write_text(
        "<robot name='r'><link name='a'>"
        "<visual><geometry><mesh filename='meshes/a.stl'/></geometry></visual>"
        "<collision><geometry><mesh filename='meshes/a.stl'/></geometry></collision>"
        "<visual><geometry><mesh filename='package://pkg/b.stl'/></geometry></visual>"
        "</link></robot>"
    )
    with _urdf_for_viewing(urdf, collision=False) as copy:
        root = ET.parse(copy).getroot()
        assert copy != urdf and root.find("link/collision") is None
        names = [m.get("filename") for m in root.iter("mesh")]
    assert names == [str((tmp_path / "meshes" / "a.stl").resolve()), "package://pkg/b.stl"]
    assert not copy.exists()  # the temporary copy is gone
    with _urdf_for_viewing(urdf, collision=True) as same:
        assert same == urdf


def test_each_sensor_keeps_one_colour_in_every_signal_plot(tmp_path):
    from oio_slam.types import Observation, SensorSample

    path = tmp_path / "signals.rrd"
    with TrialViz(VizConfig(rrd_path=str(path), urdf_meshes=False)) as v:
        for k in range(6):
            v.log_sample(SensorSample(0.1 * k, k % 2, "mox", 1.0 + 0.01 * k))
            v.log_observation(Observation(0.1 * k, k % 2, -3.0, 0.3, 0.05, k % 3 == 0, 2.0))
    colours: dict[str, list[int]] = {}
    for c in chunk.RrdReader(path).stream():
        if not c.entity_path.startswith("/signals/"):
            continue
        rb = c.to_record_batch()
        if "SeriesLines:colors" in rb.schema.names:
            colours[c.entity_path] = [
                v for row in rb.column("SeriesLines:colors").to_pylist() for v in row
            ]
    plots = ("raw", "filtered", "rssi", "bout")
    assert set(colours) == {f"/signals/{p}/s{i}" for p in plots for i in (0, 1)}
    for i in (0, 1):
        assert len({tuple(colours[f"/signals/{p}/s{i}"]) for p in plots}) == 1
    assert colours["/signals/rssi/s0"] != colours["/signals/rssi/s1"]
