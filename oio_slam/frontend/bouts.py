"""Bout detection: the paper's moving-average rule and a Schmuker-style event detector.

Each detector exists twice: a batch function over a whole signal (vectorised numpy) and an
online class fed one sample at a time. Both do the same floating-point operations in the same
order, so they give bit-identical output on the same stream (tested with hypothesis).

Paper rule (France & Daescu, "Bout Detection")::

    y'_t    = mean(y_{t-w+1} .. y_t)          trailing window w = 5 (fewer at the start)
    delta_t = y'_t - y'_{t-1}
    bout_t  = delta_t > delta_{t-1}  and  y'_t > baseline(y_0 .. y_4)

The window is trailing (causal) so that it can run online; the baseline is the mean (or max)
of the first n_baseline raw measurements, and no bout is reported before they are complete.
The rule is literal: delta_t > delta_{t-1} is an accelerating rise.

Schmuker-style (Schmuker et al. 2016, bouts as rising edges of the filtered signal): the
signal is low-passed with a causal, truncated exponential kernel (half-life h samples, length
L, normalised), differentiated (first difference), and each maximal run with derivative >
deriv_threshold is a candidate bout; its rise is the filtered value above the value just
before the run. A sample is flagged once the rise reaches amplitude_threshold; a bout event
(onset index, offset index, amplitude) is emitted when the run ends and its amplitude reaches
the threshold. A run still open at the end of a stream emits no event.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from oio_slam.errors import ConfigError, MeasurementError

BaselineKind = Literal["mean", "max"]


def _finite_1d(y) -> np.ndarray:
    arr = np.asarray(y, dtype=np.float64)
    if arr.ndim != 1:
        raise MeasurementError(f"a bout detector needs a 1-D signal, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MeasurementError("bout detector input contains NaN/inf; drop bad samples first")
    return arr


# --- paper rule ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class PaperBoutConfig:
    """window: moving-average length (paper: 5). n_baseline: number of initial raw samples
    forming the baseline (paper: 5). baseline: "mean" or "max" of those samples."""

    window: int = 5
    n_baseline: int = 5
    baseline: BaselineKind = "mean"

    def __post_init__(self) -> None:
        if not (isinstance(self.window, int) and self.window >= 1):
            raise ConfigError(f"paper bout window must be an integer >= 1, got {self.window!r}")
        if not (isinstance(self.n_baseline, int) and self.n_baseline >= 1):
            raise ConfigError(f"n_baseline must be an integer >= 1, got {self.n_baseline!r}")
        if self.baseline not in ("mean", "max"):
            raise ConfigError(f"baseline must be 'mean' or 'max', got {self.baseline!r}")


def _baseline(values, kind: str) -> float:
    if kind == "max":
        return float(max(values))
    s = float(values[0])
    for v in values[1:]:
        s = s + float(v)
    return s / len(values)


def paper_moving_average(y, window: int = 5) -> np.ndarray:
    """Trailing moving average y'_t of (N,) y over min(t + 1, window) samples."""
    y = _finite_1d(y)
    n = y.size
    out = np.empty(n)
    head = min(window - 1, n)
    for t in range(head):  # expanding start, same summation order as the online detector
        s = float(y[0])
        for j in range(1, t + 1):
            s = s + float(y[j])
        out[t] = s / (t + 1)
    if n >= window:
        m = n - window + 1
        s = y[0:m].copy()
        for j in range(1, window):
            s = s + y[j : j + m]
        out[window - 1 :] = s / window
    return out


def paper_bouts(y, config: PaperBoutConfig | None = None) -> np.ndarray:
    """The paper's rule on (N,) raw measurements y -> (N,) bool (moving toward the source)."""
    cfg = config or PaperBoutConfig()
    y = _finite_1d(y)
    n = y.size
    out = np.zeros(n, dtype=bool)
    if n < max(cfg.n_baseline, 3):
        return out
    ma = paper_moving_average(y, cfg.window)
    delta = np.zeros(n)
    delta[1:] = ma[1:] - ma[:-1]
    base = _baseline(y[: cfg.n_baseline], cfg.baseline)
    idx = np.arange(n)
    prev = np.zeros(n)
    prev[1:] = delta[:-1]
    out = (idx >= max(cfg.n_baseline, 2)) & (delta > prev) & (ma > base)
    return out


class PaperBoutDetector:
    """Online form of :func:`paper_bouts`: ``update(y_t) -> bool`` gives the same flags."""

    def __init__(self, config: PaperBoutConfig | None = None) -> None:
        self.config = config or PaperBoutConfig()
        self._buf: deque[float] = deque(maxlen=self.config.window)
        self._first: list[float] = []
        self._baseline: float | None = None
        self._t = 0
        self._ma_prev = math.nan
        self._delta_prev = 0.0

    @property
    def baseline(self) -> float | None:
        """The baseline of the first n_baseline samples, None until they are in."""
        return self._baseline

    def update(self, y: float) -> bool:
        y = float(y)
        if not math.isfinite(y):
            raise MeasurementError("bout detector input is NaN/inf; drop bad samples first")
        cfg = self.config
        self._buf.append(y)
        it = iter(self._buf)
        s = next(it)
        for v in it:
            s = s + v
        ma = s / len(self._buf)
        delta = 0.0 if self._t == 0 else ma - self._ma_prev
        if self._baseline is None:
            self._first.append(y)
            if len(self._first) == cfg.n_baseline:
                self._baseline = _baseline(self._first, cfg.baseline)
        out = (
            self._t >= max(cfg.n_baseline, 2)
            and self._baseline is not None
            and delta > self._delta_prev
            and ma > self._baseline
        )
        self._ma_prev = ma
        self._delta_prev = delta
        self._t += 1
        return bool(out)


# --- Schmuker-style ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class SchmukerConfig:
    """halflife_samples: exponential kernel half-life [samples]; kernel_length: FIR length
    [samples]; amplitude_threshold: minimum rise of the filtered signal (signal units);
    deriv_threshold: the derivative must exceed this (>= 0, signal units per sample)."""

    halflife_samples: float = 2.0
    kernel_length: int = 10
    amplitude_threshold: float = 0.05
    deriv_threshold: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.halflife_samples) and self.halflife_samples > 0):
            raise ConfigError(f"halflife_samples must be > 0, got {self.halflife_samples!r}")
        if not (isinstance(self.kernel_length, int) and self.kernel_length >= 1):
            raise ConfigError(f"kernel_length must be an integer >= 1, got {self.kernel_length!r}")
        if not (math.isfinite(self.amplitude_threshold) and self.amplitude_threshold >= 0):
            raise ConfigError("amplitude_threshold must be finite and >= 0")
        if not (math.isfinite(self.deriv_threshold) and self.deriv_threshold >= 0):
            raise ConfigError("deriv_threshold must be finite and >= 0")

    def kernel(self) -> np.ndarray:
        """(L,) weights w_k, k = 0 (newest) .. L-1 (oldest), summing to 1."""
        k = np.arange(self.kernel_length, dtype=np.float64)
        w = 2.0 ** (-k / self.halflife_samples)
        return w / w.sum()


@dataclass(frozen=True, slots=True)
class BoutEvent:
    """One detected bout: onset_index / offset_index are the first / last sample of the rising
    run (sample indices in the stream fed to the detector), amplitude the filtered rise
    (signal units), onset_t_s / offset_t_s their times when times were given (else nan)."""

    onset_index: int
    offset_index: int
    amplitude: float
    onset_t_s: float = math.nan
    offset_t_s: float = math.nan


@dataclass(frozen=True, slots=True)
class SchmukerResult:
    """Batch output: filtered (N,), derivative (N,), flags (N,) bool, events (closed bouts)."""

    filtered: np.ndarray
    derivative: np.ndarray
    flags: np.ndarray
    events: tuple[BoutEvent, ...]


def schmuker_filter(y, config: SchmukerConfig | None = None) -> np.ndarray:
    """Causal FIR exponential low-pass of (N,) y, the start padded with y[0]."""
    cfg = config or SchmukerConfig()
    y = _finite_1d(y)
    n = y.size
    if n == 0:
        return y.copy()
    w = cfg.kernel()
    L = w.size
    pad = np.concatenate([np.full(L - 1, y[0]), y])
    f = w[L - 1] * pad[0:n]  # oldest term first, same order as the online detector
    for k in range(L - 2, -1, -1):
        f = f + w[k] * pad[L - 1 - k : L - 1 - k + n]
    return f


def schmuker_bouts(y, config: SchmukerConfig | None = None, t_s=None) -> SchmukerResult:
    """Schmuker-style detector on (N,) y; optional (N,) times t_s [s] label the events."""
    cfg = config or SchmukerConfig()
    y = _finite_1d(y)
    n = y.size
    f = schmuker_filter(y, cfg)
    d = np.zeros(n)
    if n > 1:
        d[1:] = f[1:] - f[:-1]
    rising = d > cfg.deriv_threshold
    if n:
        rising[0] = False
    prev = np.zeros(n, dtype=bool)
    prev[1:] = rising[:-1]
    starts = np.flatnonzero(rising & ~prev)
    run_id = np.cumsum(rising & ~prev) - 1
    base_of_run = f[starts - 1] if starts.size else np.zeros(0)
    base = np.where(rising, base_of_run[np.maximum(run_id, 0)] if starts.size else 0.0, 0.0)
    rise = f - base
    flags = rising & (rise >= cfg.amplitude_threshold)
    # Runs that end inside the stream: the sample after the last rising one is not rising.
    ends = np.flatnonzero(~rising & prev) - 1
    times = None if t_s is None else np.asarray(t_s, dtype=np.float64)
    events = []
    for r, last in enumerate(ends):
        amp = float(f[last] - base_of_run[r])
        if amp >= cfg.amplitude_threshold:
            onset = int(starts[r])
            events.append(
                BoutEvent(
                    onset_index=onset,
                    offset_index=int(last),
                    amplitude=amp,
                    onset_t_s=math.nan if times is None else float(times[onset]),
                    offset_t_s=math.nan if times is None else float(times[last]),
                )
            )
    return SchmukerResult(filtered=f, derivative=d, flags=flags, events=tuple(events))


class SchmukerBoutDetector:
    """Online form of :func:`schmuker_bouts`.

    ``update(y, t_s=nan) -> (flag, event | None)``: the flag of this sample and the bout event
    that closed at the previous sample (emitted when the rising run ends).
    """

    def __init__(self, config: SchmukerConfig | None = None) -> None:
        self.config = config or SchmukerConfig()
        self._w = [float(x) for x in self.config.kernel()]
        self._buf: deque[float] = deque(maxlen=len(self._w))
        self._k = 0
        self._f_prev = math.nan
        self._t_prev = math.nan
        self._rising_prev = False
        self._base = 0.0
        self._onset = -1
        self._onset_t = math.nan
        self.events: list[BoutEvent] = []

    def update(self, y: float, t_s: float = math.nan) -> tuple[bool, BoutEvent | None]:
        y = float(y)
        if not math.isfinite(y):
            raise MeasurementError("bout detector input is NaN/inf; drop bad samples first")
        cfg = self.config
        L = len(self._w)
        if self._k == 0:
            self._buf.extend([y] * L)
        else:
            self._buf.append(y)
        f = self._w[L - 1] * self._buf[0]
        for j in range(1, L):
            f = f + self._w[L - 1 - j] * self._buf[j]
        d = 0.0 if self._k == 0 else f - self._f_prev
        rising = self._k > 0 and d > cfg.deriv_threshold
        event = None
        if rising and not self._rising_prev:
            self._base = self._f_prev
            self._onset = self._k
            self._onset_t = t_s
        elif self._rising_prev and not rising:
            amp = self._f_prev - self._base
            if amp >= cfg.amplitude_threshold:
                event = BoutEvent(
                    onset_index=self._onset,
                    offset_index=self._k - 1,
                    amplitude=float(amp),
                    onset_t_s=float(self._onset_t),
                    offset_t_s=float(self._t_prev),
                )
                self.events.append(event)
        flag = rising and (f - self._base) >= cfg.amplitude_threshold
        self._f_prev = f
        self._t_prev = t_s
        self._rising_prev = rising
        self._k += 1
        return bool(flag), event
