"""The online frontend: SensorSamples in, Observations (and belief-map range windows) out.

One observation per sensing action per sensor:

- MOX: samples are inverted one by one (divider -> R_s -> compensated ratio -> ppm) and
  averaged over a sensing action of ``action.mox_action_s`` (the paper: 1.0 s): an action
  opens at its first sample and closes at the sample after which one more sample at the
  current rate would reach mox_action_s (first sample at 0.1 s, 10 Hz: closed at 1.0 s), or
  when a sample of that sensor arrives mox_action_s or more after the first one (a gap),
  or on :meth:`Frontend.flush` (call it at the end of each controller action to align
  exactly). Alternating bursts and continuous streams both work. The observation is
  stamped with the action's last sample time. With mox_action_s = 0 every sample is an
  observation. With ``mox_baseline.mode = "initial"`` the
  first ``n_samples`` valid samples of each sensor (taken in clean air, as the paper
  guarantees) estimate that unit's R0 and produce no observation.
- EC: the samples of one potential step inside the fit window
  ``[ec_fit.window_start_s, ec_fit.window_end_s]`` (time since the step) give one Cottrell
  regression; the observation is emitted when a sample past the window (or of a new step)
  arrives, or on flush.

Each observation carries the log-distance rssi of the concentration estimate, the range at
the calibrated source strength and its sigma (the rssi noise plus the estimate's standard
error), the bout flag of the configured detector (fed warm estimates only) and the warm-up
flag. :func:`run_frontend` runs the same code on a list.

Bad samples are dropped and counted in ``frontend.stats`` with a logged reason (WARNING the
first time per sensor and reason, DEBUG after), or raise MeasurementError when
``config.strict``. Drop reasons: unknown_sensor, wrong_kind, bad_time, time_backwards,
nan_value, zero_voltage, negative_value, saturated, bad_step_time, bad_step_id, env_missing
(env_policy "drop"), bad_compensation, ec_window_too_few, ec_fit_failed, nonfinite_output.
A missing T/RH replaced by the last or reference values is counted as env_substituted.

With ``dynamics.enabled`` each observation's concentration goes through the response
inversion of :mod:`oio_slam.frontend.dynamics` before the range model: MOX, the action's
mean reading plus tau times the slope of the sensor's raw samples in the last
``dynamics.mox.window_s``; EC, the step's estimate plus tau times the slope of the sensor's
step estimates in the last ``dynamics.ec.window_s`` (stamped at their potential steps). Its
standard error carries the derivative's noise. Too few points for a slope: dropped, counted
as dynamics_too_few; an EC step with no earlier step in the window (the sensor's first, or
the first after a pause) yields none and counts as dynamics_warmup. ``Observation.value``
stays the sensor's own (lagged) ratio.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import numpy as np

from oio_slam.errors import MeasurementError
from oio_slam.frontend.bouts import BoutEvent, PaperBoutDetector, SchmukerBoutDetector
from oio_slam.frontend.config import FrontendConfig
from oio_slam.frontend.dynamics import invert_lag
from oio_slam.frontend.ec import ec_ratio, fit_cottrell
from oio_slam.frontend.mox import invert_mox, mox_baseline_resistance
from oio_slam.frontend.stereo import RangeWindow, StereoPairer
from oio_slam.models.sensors import (
    MoxParams,
    cottrell_concentration,
    cottrell_slope,
    mox_resistance_from_voltage,
)
from oio_slam.types import Observation, SensorSample

logger = logging.getLogger(__name__)

DROP_REASONS = (
    "unknown_sensor",
    "wrong_kind",
    "bad_time",
    "time_backwards",
    "nan_value",
    "zero_voltage",
    "negative_value",
    "saturated",
    "bad_step_time",
    "bad_step_id",
    "env_missing",
    "bad_compensation",
    "ec_window_too_few",
    "ec_fit_failed",
    "nonfinite_output",
    "dynamics_too_few",
)


class FrontendStats:
    """Counters: ``stats["time_backwards"]``, ``stats.dropped`` (total drops), ``as_dict()``.

    Besides the drop reasons: samples_in, samples_used, observations, env_substituted,
    baseline_samples (MOX samples spent estimating R0), ec_outside_window (samples of a step
    outside the fit window: not an error), dynamics_warmup (EC steps that start a sensor's
    derivative window, at the start or after a pause: no observation, not an error).
    """

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()

    def __getitem__(self, key: str) -> int:
        return self.counts[key]

    @property
    def dropped(self) -> int:
        return sum(self.counts[r] for r in DROP_REASONS)

    def as_dict(self) -> dict[str, int]:
        return dict(self.counts)


@dataclass(slots=True)
class _Estimate:
    t_s: float
    sensor_id: int
    c_ppm: float
    c_se_ppm: float
    value: float


@dataclass(slots=True)
class _SensorState:
    first_t: float = math.nan
    last_t: float = -math.inf
    last_env: tuple[float, float] | None = None
    # MOX action accumulator and per-unit baseline
    acc_start: float = math.nan
    mox: MoxParams | None = None
    baseline_log: list[float] = field(default_factory=list)
    acc_t: list[float] = field(default_factory=list)
    acc_c: list[float] = field(default_factory=list)
    acc_v: list[float] = field(default_factory=list)
    # EC step window
    step_id: int | None = None
    step_done: bool = False
    ec_t: list[float] = field(default_factory=list)
    ec_ts: list[float] = field(default_factory=list)
    ec_i: list[float] = field(default_factory=list)
    ec_tc: list[float] = field(default_factory=list)
    ec_rh: list[float] = field(default_factory=list)
    # response inversion: recent (t [s], y [ppm], se [ppm]) points of this sensor
    recent: deque[tuple[float, float, float]] = field(default_factory=deque)

    def remember(self, t_s: float, y_ppm: float, se_ppm: float, window_s: float) -> None:
        """Keep the point and forget those more than window_s before it."""
        self.recent.append((t_s, y_ppm, se_ppm))
        while self.recent and self.recent[0][0] < t_s - window_s * (1.0 + 1e-9):
            self.recent.popleft()


class Frontend:
    """Online frontend for one fingertip pair. ``feed(sample) -> list[Observation]``."""

    def __init__(self, config: FrontendConfig | None = None) -> None:
        self.config = config or FrontendConfig()
        self.stats = FrontendStats()
        self._state = {i: _SensorState() for i in self.config.sensor_ids}
        ids = self.config.sensor_ids
        if self.config.bout_method == "paper":
            self._paper = {i: PaperBoutDetector(self.config.paper_bout) for i in ids}
            self._schmuker: dict[int, SchmukerBoutDetector] = {}
        else:
            self._paper = {}
            self._schmuker = {i: SchmukerBoutDetector(self.config.schmuker) for i in ids}
        self._pairer = (
            StereoPairer((ids[0], ids[1]), self.config.action.pair_max_dt_s)
            if len(ids) >= 2
            else None
        )
        self._windows: list[RangeWindow] = []
        self._warned: set[tuple[int, str]] = set()

    # --- public -------------------------------------------------------------------------

    @property
    def bout_events(self) -> dict[int, list[BoutEvent]]:
        """Schmuker bout events per sensor id (empty with bout_method "paper")."""
        return {i: det.events for i, det in self._schmuker.items()}

    def pop_windows(self) -> list[RangeWindow]:
        """Range windows formed since the last call, oldest first."""
        out, self._windows = self._windows, []
        return out

    def feed(self, sample: SensorSample) -> list[Observation]:
        """Process one sample; returns the observations it completed (often none)."""
        self.stats.counts["samples_in"] += 1
        est = self._process(sample)
        return [o for e in est if (o := self._observe(e)) is not None]

    def feed_many(self, samples: Iterable[SensorSample]) -> list[Observation]:
        out: list[Observation] = []
        for s in samples:
            out.extend(self.feed(s))
        return out

    def flush(self) -> list[Observation]:
        """Close every open MOX action and EC window (end of a sensing action or stream)."""
        est: list[_Estimate] = []
        for sid, st in self._state.items():
            e = self._close_mox(sid, st) if self.config.kind == "mox" else self._close_ec(sid, st)
            if e is not None:
                est.append(e)
        est.sort(key=lambda e: (e.t_s, e.sensor_id))
        return [o for e in est if (o := self._observe(e)) is not None]

    # --- validation -----------------------------------------------------------------------

    def _drop(self, sid: int, reason: str, detail: str, *, expected: bool = False) -> None:
        """Count a dropped sample; WARNING the first time per sensor and reason, DEBUG after
        (expected: a drop that normal operation produces, always DEBUG)."""
        msg = f"sensor {sid}: {reason}: {detail}"
        if self.config.strict:
            raise MeasurementError(msg + " (strict mode; set strict=false to drop and count)")
        self.stats.counts[reason] += 1
        if not expected and (sid, reason) not in self._warned:
            self._warned.add((sid, reason))
            logger.warning("dropped sample, %s (further drops of this kind: DEBUG)", msg)
        else:
            logger.debug("dropped sample, %s", msg)

    def _env(self, sid: int, st: _SensorState, s: SensorSample, t_ref: float, rh_ref: float):
        v = self.config.validation
        t_c, rh = s.temperature_c, s.humidity_pct
        ok = (
            math.isfinite(t_c)
            and math.isfinite(rh)
            and v.t_range_c[0] <= t_c <= v.t_range_c[1]
            and v.rh_range_pct[0] <= rh <= v.rh_range_pct[1]
        )
        if ok:
            st.last_env = (t_c, rh)
            return t_c, rh
        if v.env_policy == "drop":
            self._drop(sid, "env_missing", f"T={t_c!r} C, RH={rh!r} % missing or implausible")
            return None
        self.stats.counts["env_substituted"] += 1
        if v.env_policy == "last" and st.last_env is not None:
            return st.last_env
        return t_ref, rh_ref

    def _process(self, s: SensorSample) -> list[_Estimate]:
        sid = s.sensor_id
        st = self._state.get(sid)
        if st is None:
            self._drop(sid, "unknown_sensor", f"id not in sensor_ids {self.config.sensor_ids}")
            return []
        if s.kind != self.config.kind:
            self._drop(sid, "wrong_kind", f"kind {s.kind!r}, configured {self.config.kind!r}")
            return []
        if not math.isfinite(s.t_s):
            self._drop(sid, "bad_time", f"t_s={s.t_s!r}")
            return []
        if s.t_s < st.last_t:
            self._drop(sid, "time_backwards", f"t_s={s.t_s} after {st.last_t}")
            return []
        st.last_t = s.t_s
        if math.isnan(st.first_t):
            st.first_t = s.t_s
        if not math.isfinite(s.value):
            self._drop(sid, "nan_value", f"value={s.value!r} at t={s.t_s}")
            return []
        if self.config.kind == "mox":
            return self._process_mox(sid, st, s)
        return self._process_ec(sid, st, s)

    # --- MOX --------------------------------------------------------------------------------

    def _process_mox(self, sid: int, st: _SensorState, s: SensorSample) -> list[_Estimate]:
        p = self.config.mox
        margin = self.config.validation.mox_saturation_margin_v
        v = s.value
        if v == 0.0:
            self._drop(sid, "zero_voltage", f"V=0 at t={s.t_s} (open circuit or ADC fault)")
            return []
        if v < 0.0:
            self._drop(sid, "negative_value", f"V={v} at t={s.t_s}")
            return []
        if v <= margin or v >= p.v_c_v - margin:
            self._drop(sid, "saturated", f"V={v} outside ({margin}, {p.v_c_v - margin}) V")
            return []
        env = self._env(sid, st, s, p.t_ref_c, p.rh_ref_pct)
        if env is None:
            return []
        if st.mox is None:
            bl = self.config.mox_baseline
            if bl.mode == "config":
                st.mox = p
            else:
                r_s = float(mox_resistance_from_voltage(v, p))
                r0_env = float(mox_baseline_resistance(env[0], env[1], p))
                st.baseline_log.append(math.log(r_s / r0_env))
                self.stats.counts["baseline_samples"] += 1
                if len(st.baseline_log) == bl.n_samples:
                    scale = math.exp(sum(st.baseline_log) / bl.n_samples)
                    st.mox = replace(p, r0_ohm=p.r0_ohm * scale)
                    logger.info(
                        "sensor %d: clean-air R0 estimated %.1f ohm (config %.1f ohm)",
                        sid,
                        st.mox.r0_ohm,
                        p.r0_ohm,
                    )
                return []
        p = st.mox
        reading = invert_mox(v, env[0], env[1], p)
        ok = math.isfinite(reading.ratio) and reading.ratio > 0 and math.isfinite(reading.c_ppm)
        if not ok:
            self._drop(sid, "bad_compensation", f"ratio={reading.ratio} at T/RH={env}")
            return []
        self.stats.counts["samples_used"] += 1
        a = self.config.action.mox_action_s
        if a == 0.0:
            if self.config.dynamics.enabled:
                st.remember(s.t_s, reading.c_ppm, math.nan, self.config.dynamics.mox.window_s)
                return self._unlag_mox(sid, st, [s.t_s], reading.ratio)
            return [_Estimate(s.t_s, sid, reading.c_ppm, 0.0, reading.ratio)]
        full = a * (1.0 - 1e-6)
        out = []
        if st.acc_t and s.t_s - st.acc_start >= full:  # a gap: the previous action is over
            e = self._close_mox(sid, st)
            if e is not None:
                out.append(e)
        if not st.acc_t:
            st.acc_start = s.t_s
        dt = s.t_s - st.acc_t[-1] if st.acc_t else 0.0
        if self.config.dynamics.enabled:
            st.remember(s.t_s, reading.c_ppm, math.nan, self.config.dynamics.mox.window_s)
        st.acc_t.append(s.t_s)
        st.acc_c.append(reading.c_ppm)
        st.acc_v.append(reading.ratio)
        # One more sample at the current rate would reach the action length: close now (no
        # waiting for the next sample, which with alternating sensors comes an action later).
        if dt > 0.0 and (s.t_s - st.acc_start) + dt >= full:
            e = self._close_mox(sid, st)
            if e is not None:
                out.append(e)
        return out

    def _close_mox(self, sid: int, st: _SensorState) -> _Estimate | None:
        if not st.acc_c:
            return None
        c = np.asarray(st.acc_c)
        n = c.size
        if self.config.dynamics.enabled:
            acc_t, value = st.acc_t, float(np.mean(st.acc_v))
            st.acc_t, st.acc_c, st.acc_v, st.acc_start = [], [], [], math.nan
            out = self._unlag_mox(sid, st, acc_t, value)
            return out[0] if out else None
        se = float(np.std(c, ddof=1) / math.sqrt(n)) if n > 1 else 0.0
        e = _Estimate(st.acc_t[-1], sid, float(np.mean(c)), se, float(np.mean(st.acc_v)))
        st.acc_t, st.acc_c, st.acc_v, st.acc_start = [], [], [], math.nan
        return e

    def _unlag_mox(
        self, sid: int, st: _SensorState, acc_t: list[float], value: float
    ) -> list[_Estimate]:
        """The response inversion of one MOX action (sample times acc_t [s]): its mean reading
        plus tau times the slope of the samples in the derivative window."""
        resp = self.config.dynamics.mox
        t_end = acc_t[-1]
        pts = [p for p in st.recent if p[0] >= t_end - resp.window_s * (1.0 + 1e-9)]
        first = acc_t[0]
        t = np.array([p[0] for p in pts])
        y = np.array([p[1] for p in pts])
        # the action's samples in the window carry the mean (all of them with window_s at
        # least the action's length; else the latest window_s of it)
        in_action = t >= first
        weights = in_action / max(int(np.count_nonzero(in_action)), 1)
        if len(pts) < resp.min_points:
            self._drop(
                sid,
                "dynamics_too_few",
                f"{len(pts)} samples in the {resp.window_s} s derivative window at t={t_end}, "
                f"need {resp.min_points}",
            )
            return []
        try:
            inv = invert_lag(
                t, y, weights, tau_rise_s=resp.tau_rise_s, tau_decay_s=resp.tau_decay_s
            )
        except MeasurementError as e:
            self._drop(sid, "dynamics_too_few", f"at t={t_end}: {e}")
            return []
        return [_Estimate(t_end, sid, inv.c_ppm, inv.c_se_ppm, value)]

    # --- EC ---------------------------------------------------------------------------------

    def _process_ec(self, sid: int, st: _SensorState, s: SensorSample) -> list[_Estimate]:
        p = self.config.ec
        w = self.config.ec_fit
        i = s.value
        if i < -self.config.validation.ec_negative_tolerance_a:
            noise = i >= -self.config.validation.ec_noise_floor_a
            self._drop(sid, "negative_value", f"I={i} A at t={s.t_s}", expected=noise)
            return []
        if i >= self.config.validation.ec_saturation_a:
            self._drop(sid, "saturated", f"I={i} A >= {self.config.validation.ec_saturation_a} A")
            return []
        if not (math.isfinite(s.t_step_s) and s.t_step_s > 0):
            self._drop(sid, "bad_step_time", f"t_step_s={s.t_step_s!r} (must be > 0)")
            return []
        if s.step_id < 0:
            self._drop(sid, "bad_step_id", f"step_id={s.step_id}")
            return []
        env = self._env(sid, st, s, p.t_ref_c, p.rh_ref_pct)
        if env is None:
            return []
        if not float(cottrell_slope(env[0], env[1], p)) > 0.0:
            self._drop(sid, "bad_compensation", f"T/RH={env} outside the compensation's range")
            return []
        self.stats.counts["samples_used"] += 1
        out = []
        if st.step_id is not None and s.step_id != st.step_id:
            e = self._close_ec(sid, st)
            if e is not None:
                out.append(e)
        if st.step_id != s.step_id:
            st.step_id, st.step_done = s.step_id, False
        if st.step_done or s.t_step_s < w.window_start_s:
            self.stats.counts["ec_outside_window"] += 1
        elif s.t_step_s <= w.window_end_s:
            st.ec_t.append(s.t_s)
            st.ec_ts.append(s.t_step_s)
            st.ec_i.append(i)
            st.ec_tc.append(env[0])
            st.ec_rh.append(env[1])
        else:
            self.stats.counts["ec_outside_window"] += 1
            e = self._close_ec(sid, st)
            if e is not None:
                out.append(e)
        return out

    def _close_ec(self, sid: int, st: _SensorState) -> _Estimate | None:
        if st.step_done or st.step_id is None:
            return None
        st.step_done = True
        t, ts, i, tc, rh = st.ec_t, st.ec_ts, st.ec_i, st.ec_tc, st.ec_rh
        st.ec_t, st.ec_ts, st.ec_i, st.ec_tc, st.ec_rh = [], [], [], [], []
        w = self.config.ec_fit
        p = self.config.ec
        if len(i) < w.min_samples:
            self._drop(
                sid,
                "ec_window_too_few",
                f"step {st.step_id}: {len(i)} samples in the window, need {w.min_samples}",
            )
            return None
        if w.estimator == "fit":
            try:
                fit = fit_cottrell(ts, i, tc, rh, p, fit_background=w.fit_background)
            except MeasurementError as e:
                self._drop(sid, "ec_fit_failed", f"step {st.step_id}: {e}")
                return None
            c, se = fit.c_ppm, fit.c_se_ppm
        else:
            cs = cottrell_concentration(
                np.asarray(i), np.asarray(ts), np.asarray(tc), np.asarray(rh), p
            )
            c = float(np.mean(cs))
            se = float(np.std(cs, ddof=1) / math.sqrt(cs.size))
        value = float(ec_ratio(c, w.window_end_s, p))
        if self.config.dynamics.enabled:
            return self._unlag_ec(sid, st, t[-1], t[0] - ts[0], c, se, value)
        return _Estimate(t[-1], sid, c, se, value)

    def _unlag_ec(
        self,
        sid: int,
        st: _SensorState,
        t_obs: float,
        t_step0: float,
        c: float,
        se: float,
        value: float,
    ) -> _Estimate | None:
        """The response inversion of one EC step (its estimate c, se [ppm], the potential
        step at t_step0 [s]): c plus tau times the slope of this sensor's recent steps."""
        resp = self.config.dynamics.ec
        st.remember(t_step0, c, se, resp.window_s)
        pts = list(st.recent)
        if len(pts) == 1 and resp.min_points > 1:
            # the sensor's first step, or the first after a pause longer than the window
            self.stats.counts["dynamics_warmup"] += 1
            return None
        if len(pts) < resp.min_points:
            self._drop(
                sid,
                "dynamics_too_few",
                f"step at t={t_step0}: {len(pts)} steps in the {resp.window_s} s derivative "
                f"window, need {resp.min_points}",
            )
            return None
        weights = np.zeros(len(pts))
        weights[-1] = 1.0
        try:
            inv = invert_lag(
                [p[0] for p in pts],
                [p[1] for p in pts],
                weights,
                tau_rise_s=resp.tau_rise_s,
                tau_decay_s=resp.tau_decay_s,
                se_ppm=[p[2] for p in pts],
            )
        except MeasurementError as e:
            self._drop(sid, "dynamics_too_few", f"step at t={t_step0}: {e}")
            return None
        return _Estimate(t_obs, sid, inv.c_ppm, inv.c_se_ppm, value)

    # --- estimate -> observation -----------------------------------------------------------

    def _observe(self, e: _Estimate) -> Observation | None:
        cfg = self.config
        st = self._state[e.sensor_id]
        warmup = cfg.warmup.mox_s if cfg.kind == "mox" else cfg.warmup.ec_s
        warm = (e.t_s - st.first_t) >= warmup
        model = cfg.rssi
        c = max(e.c_ppm, 0.0)
        if not (math.isfinite(c) and math.isfinite(e.c_se_ppm) and math.isfinite(e.value)):
            detail = f"c={e.c_ppm}, se={e.c_se_ppm}, value={e.value}"
            self._drop(e.sensor_id, "nonfinite_output", detail)
            return None
        rssi = model.rssi_from_concentration(c)
        meas_sigma = model.rssi_sigma_from_concentration(c, e.c_se_ppm)
        rng = model.range_from_rssi(rssi, meas_sigma)
        bout = False
        if warm:
            if cfg.bout_method == "paper":
                bout = self._paper[e.sensor_id].update(c)
            else:
                bout, _ = self._schmuker[e.sensor_id].update(c, e.t_s)
        obs = Observation(
            t_s=e.t_s,
            sensor_id=e.sensor_id,
            rssi=rssi,
            range_m=rng.range_m,
            range_sigma_m=rng.sigma_m,
            bout=bool(bout),
            value=e.value,
            warm=bool(warm),
        )
        self.stats.counts["observations"] += 1
        if self._pairer is not None:
            win = self._pairer.add(obs)
            if win is not None:
                self._windows.append(win)
        return obs


@dataclass(frozen=True, slots=True)
class FrontendResult:
    """Output of :func:`run_frontend`: observations and windows in emission order, the
    Schmuker events per sensor, and the stats counters."""

    observations: tuple[Observation, ...]
    windows: tuple[RangeWindow, ...]
    bout_events: dict[int, tuple[BoutEvent, ...]]
    stats: dict[str, int]


def run_frontend(
    samples: Iterable[SensorSample], config: FrontendConfig | None = None
) -> FrontendResult:
    """Batch: the online :class:`Frontend` over a whole list, then flushed (same code path)."""
    fe = Frontend(config)
    obs = fe.feed_many(samples)
    obs.extend(fe.flush())
    return FrontendResult(
        observations=tuple(obs),
        windows=tuple(fe.pop_windows()),
        bout_events={i: tuple(ev) for i, ev in fe.bout_events.items()},
        stats=fe.stats.as_dict(),
    )
