"""Bout detectors: online == batch bit for bit (hypothesis), and each rule's behaviour."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.frontend import (
    PaperBoutConfig,
    PaperBoutDetector,
    SchmukerBoutDetector,
    SchmukerConfig,
    paper_bouts,
    paper_moving_average,
    schmuker_bouts,
)

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
signals = st.lists(finite, min_size=0, max_size=400)
# Random walks: realistic streams with long runs of rising/falling values and plateaus.
walks = st.lists(st.sampled_from([-1.0, 0.0, 0.0, 0.5, 1.0, 3.0]), min_size=0, max_size=600).map(
    lambda steps: list(np.cumsum(steps) * 0.1)
)
paper_cfgs = st.builds(
    PaperBoutConfig,
    window=st.integers(1, 9),
    n_baseline=st.integers(1, 9),
    baseline=st.sampled_from(["mean", "max"]),
)
schmuker_cfgs = st.builds(
    SchmukerConfig,
    halflife_samples=st.floats(0.3, 10.0),
    kernel_length=st.integers(1, 25),
    amplitude_threshold=st.sampled_from([0.0, 0.01, 0.1, 1.0]),
    deriv_threshold=st.sampled_from([0.0, 1e-3, 0.05]),
)


@settings(max_examples=150, deadline=None)
@given(y=st.one_of(signals, walks), cfg=paper_cfgs)
def test_paper_online_equals_batch(y, cfg):
    det = PaperBoutDetector(cfg)
    online = np.array([det.update(v) for v in y], dtype=bool)
    np.testing.assert_array_equal(online, paper_bouts(y, cfg))


@settings(max_examples=150, deadline=None)
@given(y=st.one_of(signals, walks), cfg=schmuker_cfgs)
def test_schmuker_online_equals_batch(y, cfg):
    t = [0.5 * k for k in range(len(y))]
    det = SchmukerBoutDetector(cfg)
    flags = []
    events = []
    for v, tk in zip(y, t, strict=True):
        flag, ev = det.update(v, tk)
        flags.append(flag)
        if ev is not None:
            events.append(ev)
    batch = schmuker_bouts(y, cfg, t_s=t)
    np.testing.assert_array_equal(np.array(flags, dtype=bool), batch.flags)
    assert tuple(events) == batch.events
    assert tuple(det.events) == batch.events


def test_online_equals_batch_on_a_long_noisy_stream():
    rng = np.random.default_rng(3)
    y = np.cumsum(rng.normal(0, 1, 20_000)) + 5 * np.sin(np.arange(20_000) / 50)
    det = PaperBoutDetector()
    assert np.array_equal([det.update(v) for v in y], paper_bouts(y))
    sdet = SchmukerBoutDetector(SchmukerConfig(amplitude_threshold=2.0))
    flags = [sdet.update(v)[0] for v in y]
    res = schmuker_bouts(y, SchmukerConfig(amplitude_threshold=2.0))
    assert np.array_equal(flags, res.flags)
    assert len(res.events) > 10 and tuple(sdet.events) == res.events


def test_paper_moving_average_matches_definition():
    y = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 10.0])
    ma = paper_moving_average(y, 5)
    np.testing.assert_allclose(ma, [1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.6])


def test_paper_rule_fires_on_accelerating_rise_above_baseline_only():
    flat = [1.0] * 10
    accel = [1.0 + 0.1 * k * k for k in range(1, 11)]  # delta grows: toward the source
    y = np.array(flat + accel)
    flags = paper_bouts(y)
    assert not flags[:10].any()
    assert flags[12:].all()
    # a constant-slope rise: delta_t == delta_{t-1} once the window is full, so no bout
    lin = np.array(flat + [1.0 + 0.5 * k for k in range(1, 30)])
    assert not paper_bouts(lin)[20:].any()
    # an accelerating signal that stays below the baseline never fires
    below = np.array([10.0] * 5 + [1.0 + 0.01 * k * k for k in range(30)])
    assert not paper_bouts(below).any()


def test_paper_rule_needs_the_baseline_first():
    y = [0.0, 1.0, 4.0, 9.0, 16.0, 25.0, 36.0]
    flags = paper_bouts(y, PaperBoutConfig(n_baseline=5))
    assert not flags[:5].any() and flags[5:].all()


def test_schmuker_detects_pulses_with_onset_offset_and_threshold():
    y = np.zeros(200)
    y[50:60] = 1.0  # a big pulse
    y[120:125] = 0.02  # a small one under the threshold
    cfg = SchmukerConfig(halflife_samples=2.0, kernel_length=10, amplitude_threshold=0.1)
    res = schmuker_bouts(y, cfg, t_s=np.arange(200) * 0.1)
    assert len(res.events) == 1
    ev = res.events[0]
    assert ev.onset_index == 50
    assert 58 <= ev.offset_index <= 59
    assert 0.8 < ev.amplitude <= 1.0
    assert ev.onset_t_s == pytest.approx(5.0)
    assert res.flags[52] and not res.flags[:50].any() and not res.flags[100:].any()


def test_schmuker_open_bout_at_end_emits_no_event():
    y = np.concatenate([np.zeros(20), np.linspace(0, 5, 20)])
    res = schmuker_bouts(y)
    assert res.events == () and res.flags[-1]


def test_detectors_reject_nan_and_bad_config():
    with pytest.raises(MeasurementError):
        paper_bouts([1.0, math.nan, 2.0])
    with pytest.raises(MeasurementError):
        PaperBoutDetector().update(math.inf)
    with pytest.raises(MeasurementError):
        SchmukerBoutDetector().update(math.nan)
    with pytest.raises(ConfigError):
        PaperBoutConfig(window=0)
    with pytest.raises(ConfigError):
        SchmukerConfig(halflife_samples=-1.0)
    with pytest.raises(ConfigError):
        PaperBoutConfig(baseline="median")
