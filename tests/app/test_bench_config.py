"""`oio-slam bench --range-calibration FILE --config TRIAL.toml`: the files reach every trial,
are checked before any trial runs (a calibration of another sensor kind is a one-line error),
and --resume tells trials of different calibrations apart."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import pytest

from oio_slam.app import bench
from oio_slam.app.bench import GridSpec, prepare_grid, run_grid
from oio_slam.app.pipeline import load_calibration, range_calibration_sensor
from oio_slam.cli import main
from oio_slam.errors import ConfigError

pytestmark = pytest.mark.timeout(240)
PACKAGED = resources.files("oio_slam") / "data" / "calibration"


def _calibration(tmp_path: Path, kind: str, *, a_db: float | None = None, key: bool = True):
    """A copy of the packaged calibration of ``kind`` (A changed to a_db), with or without
    its sensor key and its header comment."""
    text = (PACKAGED / f"{kind}.toml").read_text()
    body = text[text.index("[log_distance_fit]") :]
    if a_db is not None:
        lines = [f"a_db = {a_db}" if ln.startswith("a_db") else ln for ln in body.splitlines()]
        body = "\n".join(lines) + "\n"
    p = tmp_path / f"my_{kind}{'' if key else '_bare'}.toml"
    p.write_text((f'sensor = "{kind}"\n' if key else "") + body)
    return p


def test_a_calibration_says_its_sensor_kind(tmp_path):
    assert range_calibration_sensor(_calibration(tmp_path, "ec")) == "ec"
    assert range_calibration_sensor(PACKAGED / "mox.toml") == "mox"  # from its header comment
    assert range_calibration_sensor(_calibration(tmp_path, "mox", key=False)) is None
    with pytest.raises(ConfigError, match="is for the ec sensor, but the trial uses mox"):
        load_calibration("mox", path=_calibration(tmp_path, "ec"))


def test_the_calibration_reaches_every_trial_of_the_grid(tmp_path):
    mine = _calibration(tmp_path, "mox", a_db=-15.0)
    grid = GridSpec(
        algos=("isam2",),
        sensors=("mox",),
        trials=1,
        time_limit_s=3.0,
        range_calibrations=(str(mine),),
    )
    setup = prepare_grid(grid)
    assert [j.range_calibration for j in setup.jobs()] == [str(mine)]
    out = tmp_path / "grid"
    result = run_grid(setup, out, workers=1)
    assert [t["range_calibration"] for t in result.trials] == [str(mine)]
    # the packaged model gives other ranges, so another trial: --resume does not reuse it
    packaged = run_grid(
        prepare_grid(GridSpec(**{**_fields(grid), "range_calibrations": ()})),
        out,
        workers=1,
        resume=True,
    )
    assert packaged.n_run == 1
    assert packaged.trials[0]["range_calibration"] == "oio_slam/data/calibration/mox.toml"
    again = run_grid(setup, out, workers=1, resume=True)
    assert again.n_run == 0 and again.n_reused == 1


def _fields(grid: GridSpec) -> dict:
    return {f: getattr(grid, f) for f in GridSpec.__dataclass_fields__}


def test_one_calibration_per_sensor_kind(tmp_path):
    mox, ec = _calibration(tmp_path, "mox"), _calibration(tmp_path, "ec")
    both = prepare_grid(
        GridSpec(algos=("gradient",), sensors=("mox", "ec"), range_calibrations=(str(mox), str(ec)))
    )
    assert {j.sensor: j.range_calibration for j in both.jobs()} == {"mox": str(mox), "ec": str(ec)}
    with pytest.raises(ConfigError, match="gives none for ec"):
        prepare_grid(
            GridSpec(algos=("gradient",), sensors=("mox", "ec"), range_calibrations=(str(mox),))
        )
    bare = _calibration(tmp_path, "mox", key=False)
    assert prepare_grid(
        GridSpec(algos=("gradient",), sensors=("mox",), range_calibrations=(str(bare),))
    ).calibrations == {"mox": str(bare)}
    with pytest.raises(ConfigError, match="does not say its sensor kind"):
        prepare_grid(
            GridSpec(
                algos=("gradient",), sensors=("mox", "ec"), range_calibrations=(str(bare), str(ec))
            )
        )


@pytest.mark.parametrize(
    "files,sensors,message",
    [
        (["ec"], "mox", "is for the ec sensor, but the grid runs mox: pass --sensors ec"),
        (["mox"], None, "gives none for ec"),
        (["mox", "mox"], "mox", "two range calibrations for mox"),
        (["missing"], "mox", "cannot read it"),
    ],
)
def test_bad_calibrations_are_one_line_before_any_trial(
    files, sensors, message, tmp_path, monkeypatch, capsys
):
    paths = {k: _calibration(tmp_path, k) for k in ("mox", "ec")}
    argv = ["bench", "--out", str(tmp_path / "grid"), "--trials", "1", "--algos", "gradient"]
    if sensors:
        argv += ["--sensors", sensors]
    for f in files:
        argv += ["--range-calibration", str(paths.get(f, tmp_path / "nope.toml"))]
    spawned = []
    monkeypatch.setattr(bench, "run_jobs", lambda *a, **k: spawned.append(a))
    assert main(argv) == 1 and spawned == []
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err


def test_the_config_file_applies_to_every_trial(tmp_path, capsys):
    cfg = tmp_path / "trial.toml"
    cfg.write_text(
        '[trial]\nscenario = "stillair"\ntime_limit_s = 2.0\n'
        "[safety]\nenabled = false\n"
        "[loop]\nstall_s = 30.0\n"
    )
    out = tmp_path / "grid"
    argv = ["bench", "--out", str(out), "--trials", "1", "--algos", "gradient", "--sensors", "mox"]
    assert main([*argv, "--workers", "1", "--config", str(cfg)]) == 0
    rows = json.loads((out / "results.json").read_text())["trials"]
    # the file's scenario and time limit; its [safety] table reached the trial
    assert [(r["scenario"], r["time_limit_s"], r["safety_refusals"]) for r in rows] == [
        ("stillair", 2.0, None)
    ]
    assert f"trial configuration {cfg} applied" in (out / "summary.md").read_text()
    # the grid's flags win over the file
    out2 = tmp_path / "grid2"
    argv2 = [a if a != str(out) else str(out2) for a in argv]
    assert main([*argv2, "--config", str(cfg), "--scenario", "default", "--time-limit", "3"]) == 0
    rows = json.loads((out2 / "results.json").read_text())["trials"]
    assert [(r["scenario"], r["time_limit_s"], r["safety_refusals"]) for r in rows] == [
        ("default", 3.0, None)
    ]
    capsys.readouterr()


@pytest.mark.parametrize(
    "text,algos,message",
    [
        ("[loop]\nstal_s = 3.0\n", "gradient", "unknown key(s) ['stal_s']"),
        ("[safety]\ntable_z_m = 'low'\n", "gradient", "table_z_m must be"),
        ("[policy]\nstep_m = 0.05\n", "gradient,isam2", "configures one policy"),
    ],
)
def test_a_bad_config_is_one_line_before_any_trial(
    text, algos, message, tmp_path, monkeypatch, capsys
):
    cfg = tmp_path / "trial.toml"
    cfg.write_text(text)
    spawned = []
    monkeypatch.setattr(bench, "run_jobs", lambda *a, **k: spawned.append(a))
    argv = ["bench", "--out", str(tmp_path / "g"), "--algos", algos, "--config", str(cfg)]
    assert main(argv) == 1 and spawned == []
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err


def test_run_refuses_a_calibration_of_another_sensor_kind(tmp_path, capsys):
    ec = _calibration(tmp_path, "ec")
    assert main(["run", "--sensor", "mox", "--range-calibration", str(ec)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is for the ec sensor, but the trial uses mox" in err
