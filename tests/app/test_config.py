"""oio_slam.config: the one loader, the validators, trial files and command-line overrides."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from oio_slam.app.pipeline import load_trial_config
from oio_slam.config import (
    TrialConfig,
    TrialSpec,
    apply_overrides,
    finite,
    in_range,
    load,
    nonneg,
    one_of,
    override,
    positive,
)
from oio_slam.errors import ConfigError

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "trial.toml"


@dataclass(frozen=True, slots=True, kw_only=True)
class Inner:
    gain: float = 1.0
    mode: Literal["fast", "slow"] = "fast"


@dataclass(frozen=True, slots=True, kw_only=True)
class Outer:
    name: str = "x"
    count: int = 1
    offsets_m: tuple[float, ...] = (0.0,)
    point_m: tuple[float, float] | None = None
    inner: Inner = field(default_factory=Inner)

    def __post_init__(self) -> None:
        positive("count", self.count)


def test_load_builds_nested_frozen_dataclasses_and_converts_toml_types():
    o = load(
        Outer,
        {
            "count": 3,
            "offsets_m": [1, 2.5],
            "point_m": [1, 2],
            "inner": {"gain": 2, "mode": "slow"},
        },
        "f.toml [outer]",
    )
    assert o == Outer(
        count=3, offsets_m=(1.0, 2.5), point_m=(1.0, 2.0), inner=Inner(gain=2.0, mode="slow")
    )
    assert isinstance(o.inner.gain, float) and isinstance(o.offsets_m, tuple)


@pytest.mark.parametrize(
    "table, words",
    [
        ({"cuont": 2}, ["f.toml [outer]", "cuont", "allowed", "count", "inner"]),
        ({"count": "two"}, ["f.toml [outer].count", "integer", "'two'"]),
        ({"count": 1.5}, ["count", "integer"]),
        ({"count": True}, ["count", "integer"]),
        ({"inner": {"mode": "medium"}}, ["[outer].inner.mode", "'fast'", "'slow'", "'medium'"]),
        ({"inner": {"gain": "high"}}, ["inner.gain", "number"]),
        ({"inner": 3}, ["inner", "table"]),
        ({"point_m": [1, 2, 3]}, ["point_m", "array of 2"]),
        ({"count": 0}, ["f.toml [outer]", "count must be a positive number"]),
    ],
)
def test_a_bad_key_or_value_names_the_key_the_file_and_what_is_allowed(table, words):
    with pytest.raises(ConfigError) as e:
        load(Outer, table, "f.toml [outer]")
    for w in words:
        assert w in str(e.value)


def test_override_replaces_only_the_named_fields_nested_included():
    base = Outer(name="a", count=5, inner=Inner(gain=3.0, mode="slow"))
    o = override(base, {"inner": {"gain": 4}}, "cli")
    assert o == Outer(name="a", count=5, inner=Inner(gain=4.0, mode="slow"))
    with pytest.raises(ConfigError, match="count must be a positive"):
        override(base, {"count": -1}, "cli")


def test_validators():
    assert positive("a", 2) == 2.0 and nonneg("a", 0) == 0.0 and finite("a", -3) == -3.0
    assert in_range("a", 0.5, 0, 1) == 0.5 and one_of("a", "x", ("x", "y")) == "x"
    for check, value in (
        (positive, 0),
        (positive, float("nan")),
        (nonneg, -1e-9),
        (finite, float("inf")),
        (positive, True),
        (positive, "1"),
    ):
        with pytest.raises(ConfigError, match="^a must"):
            check("a", value)
    with pytest.raises(ConfigError, match=r"within \[0, 1\]"):
        in_range("a", 2, 0, 1)
    with pytest.raises(ConfigError, match="'x', 'y'"):
        one_of("a", "z", ("x", "y"))


def test_the_example_trial_file_loads_and_flags_override_it():
    cfg = load_trial_config(EXAMPLE)
    assert cfg.trial == TrialSpec(scenario="default")
    assert cfg.estimator["isam2"]["optimizer"] == "dogleg" and cfg.loop["stall_s"] == 15.0
    over = load_trial_config(EXAMPLE, seed=7, algo="ekf", time_limit_s=None)
    assert over.trial.seed == 7 and over.trial.algo == "ekf" and over.trial.time_limit_s is None
    assert over.estimator == cfg.estimator
    assert apply_overrides(cfg) is cfg


def test_the_example_trial_file_names_every_trial_field():
    import dataclasses
    import re

    table = EXAMPLE.read_text().split("\n[trial]\n", 1)[1].split("\n[", 1)[0]
    named = set(re.findall(r"^#?\s*([a-z_]+) =", table, flags=re.MULTILINE))
    fields = {f.name for f in dataclasses.fields(TrialSpec)}
    assert fields - named == set(), "examples/trial.toml [trial] does not name these fields"


def test_trial_file_errors_name_the_file_and_the_key(tmp_path):
    def bad(text: str, *words: str) -> None:
        p = tmp_path / "t.toml"
        p.write_text(text)
        with pytest.raises(ConfigError) as e:
            load_trial_config(p)
        for w in (str(p), *words):
            assert w in str(e.value)

    bad("[trial]\nseed = -1\n", "seed must be an integer >= 0")
    bad("[trial]\nalgo = 'astar'\n", "algo", "'isam2'")
    bad("[trail]\nseed = 1\n", "trail", "allowed")
    bad("[estimator.isam2]\nwindow_z = 3\n", "[estimator]", "window_z", "window_s")
    bad("[estimator.isam2]\nwindow_s = 'long'\n", "window_s", "number")
    bad("[estimator]\nwindow_s = 3\n", "[estimator]", "window_s", "isam2")
    bad("[frontend]\nbout_method = 'magic'\n", "bout_method")
    bad("[loop]\nstall_s = -1\n", "[loop]", "stall_s")
    bad("[loop]\ntime_limit_s = 5\n", "[loop]", "[trial]")
    bad(
        "[trial]\nalgo = 'gradient'\n[policy]\napproach_sigma_m = 0.1\n",
        "[policy]",
        "approach_sigma_m",
    )
    bad("[trial]\nalgo = 'rl'\n[policy]\nx = 1\n", "[policy]", "rl")
    bad("[nose]\nread_mode = 'both'\n", "[nose]", "read_mode", "'all'")
    bad("[nose]\nreed_mode = 'all'\n", "[nose]", "reed_mode", "read_mode")
    bad("[trial\n", "not valid TOML")
    with pytest.raises(ConfigError, match="missing.toml"):
        load_trial_config(tmp_path / "missing.toml")


def test_trial_config_tables_are_read_only():
    cfg = TrialConfig(estimator={"window_s": 5.0})
    with pytest.raises(TypeError):
        cfg.estimator["window_s"] = 1.0  # type: ignore[index]
