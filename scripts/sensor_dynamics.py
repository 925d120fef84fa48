"""Does undoing the sensors' response lag help? Re-runs the frontend on logged trials with
and without the response inversion ([frontend.dynamics], oio_slam.frontend.dynamics) and
compares, per scenario and sensor:

- the correlation of each detected reading's residual against the true source (rssi minus
  the calibrated model's expectation at the true distance) with the sensor's radial step
  since its previous reading (distance now minus distance then, < 0 toward the source), and
  of the residual's change with that step;
- the share of readings above the model's detection level;
- the ideal posterior (oio_slam.app.ideal_posterior) at the end of each trial: the peak's
  error, the mass within 10 cm of the peak, whether the truth lies in the 90 % HDR; and the
  share of all actions after 10 s with the truth in the 90 % HDR.

    python scripts/sensor_dynamics.py LOG.mcap... [--sigma honest|independent]
        [--lag-steps D] [--window-mox S] [--window-ec S] [--json PATH]

The logs need ground truth (simulated trials: ``oio-slam run ... --log PATH.mcap``). The
range model is the packaged calibration of each log's sensor and scenario, fitted on the
lagged readings: the posterior marginalises the source strength, so an offset of the
inverted readings is absorbed, their larger scatter is not modelled.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

HDR_FROM_S = 10.0


@contextlib.contextmanager
def _frontend_dynamics(enabled: bool, windows_s: dict[str, float]) -> Iterator[None]:
    """While open, the trial's frontend config (which the ideal-posterior check re-runs on
    the logged samples) has the response inversion on or off, with the derivative windows
    [s] of windows_s ("mox", "ec") where given."""
    import oio_slam.trial as trial

    original = trial.frontend_config

    def patched(kind, scenario=None, **kw):
        cfg = original(kind, scenario, **kw)
        dyn = dataclasses.replace(cfg.dynamics, enabled=enabled)
        for k, w in windows_s.items():
            dyn = dataclasses.replace(dyn, **{k: dataclasses.replace(dyn.response(k), window_s=w)})
        return dataclasses.replace(cfg, dynamics=dyn)

    trial.frontend_config = patched
    try:
        yield
    finally:
        trial.frontend_config = original


def residual_steps(
    readings, model, lag_steps: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(residual [dB], its change since the sensor's previous detected reading [dB], the
    radial step over that interval [m]) of every detected reading that has a predecessor;
    the reading of action k taken at the sensor's position of action k - lag_steps."""
    from oio_slam.frontend import detected_residuals

    d_all = np.linalg.norm(readings.sensors_m - readings.source_m, axis=2)  # (K, S)
    d = d_all[np.maximum(readings.obs_action - lag_steps, 0), readings.obs_sensor]
    mask, resid = detected_residuals(model, d, readings.obs_rssi)
    res_full = np.full(d.shape, np.nan)
    res_full[mask] = resid
    out_r, out_dr, out_step = [], [], []
    for i in np.unique(readings.obs_sensor):
        idx = np.flatnonzero(readings.obs_sensor == i)
        idx = idx[np.argsort(readings.obs_action[idx], kind="stable")]
        for a, b in zip(idx[:-1], idx[1:], strict=True):
            if np.isfinite(res_full[a]) and np.isfinite(res_full[b]):
                out_r.append(res_full[b])
                out_dr.append(res_full[b] - res_full[a])
                out_step.append(d[b] - d[a])
    return np.array(out_r), np.array(out_dr), np.array(out_step)


def _corr(x: np.ndarray, y: np.ndarray) -> float | None:
    if x.size < 3 or np.std(x) == 0 or np.std(y) == 0:
        return None
    return float(np.corrcoef(x, y)[0, 1])


def measure(
    paths: Sequence[Path], sigma: str, lag_steps: int, windows_s: dict[str, float]
) -> list[dict]:
    """One row per (scenario, sensor, inversion) with the figures of the module docstring."""
    from oio_slam.app.ideal_posterior import (
        IdealPosteriorConfig,
        make_belief,
        read_trial,
        run_check,
    )
    from oio_slam.trial import load_range_model

    # the check names its sigma "sigma" (honest | independent) or, in later versions, its
    # measurement "model" (inflated = the honest sigma | independent | ar1)
    names = {f.name for f in dataclasses.fields(IdealPosteriorConfig)}
    if "model" in names:
        choice = {"model": {"honest": "inflated"}.get(sigma, sigma)}
    else:
        choice = {"sigma": sigma}
    config = IdealPosteriorConfig(lag_steps=lag_steps, **choice)
    beliefs: dict = {}
    models: dict = {}
    groups: dict[tuple[str, str, bool], dict] = {}
    for p in paths:
        for enabled in (False, True):
            with _frontend_dynamics(enabled, windows_s):
                r = read_trial(p, "frontend")
            key = (r.sensor, r.scenario)
            if key not in beliefs:
                models[key] = load_range_model(r.sensor, r.scenario)
                beliefs[key] = make_belief(models[key], config)
            b = beliefs[key]
            res = run_check(r, b.likelihood.model, config, belief=b)
            g = groups.setdefault(
                (r.scenario, r.sensor, enabled),
                {
                    "r": [],
                    "dr": [],
                    "step": [],
                    "final": [],
                    "hdr": [],
                    "n_obs": 0,
                    "n_det": 0,
                    "logs": 0,
                },
            )
            rr, dr, step = residual_steps(r, models[key], lag_steps)
            g["r"].append(rr)
            g["dr"].append(dr)
            g["step"].append(step)
            g["final"].append(res.final)
            g["hdr"].extend(s.truth_in_hdr for s in res.steps if s.t_s >= HDR_FROM_S)
            g["n_obs"] += int(r.obs_rssi.size)
            censor = models[key].censor_db
            g["n_det"] += int(
                r.obs_rssi.size if censor is None else np.count_nonzero(r.obs_rssi > censor)
            )
            g["logs"] += 1
    rows = []
    for (scenario, sensor, enabled), g in sorted(groups.items()):
        r, dr, step = (np.concatenate(g[k]) for k in ("r", "dr", "step"))
        fin = g["final"]
        rows.append(
            {
                "scenario": scenario,
                "sensor": sensor,
                "inversion": enabled,
                "logs": g["logs"],
                "observations": g["n_obs"],
                "detected": g["n_det"] / max(g["n_obs"], 1),
                "pairs": int(step.size),
                "corr_residual_step": _corr(r, step),
                "corr_residual_change_step": _corr(dr, step),
                "final_t_s_median": float(np.median([s.t_s for s in fin])),
                "peak_error_m_median": float(np.median([s.peak_error_m for s in fin])),
                "peak_error_m_mean": float(np.mean([s.peak_error_m for s in fin])),
                "mass_10cm_median": float(np.median([s.mass_near_peak for s in fin])),
                "truth_in_hdr90_final": float(np.mean([s.truth_in_hdr for s in fin])),
                "truth_in_hdr90_actions": float(np.mean(g["hdr"])) if g["hdr"] else None,
            }
        )
    return rows


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table(rows: Sequence[dict]) -> str:
    """Markdown table of :func:`measure`'s rows."""
    head = (
        "| scenario | sensor | inversion | logs | detected | corr(r, step) | corr(dr, step) | "
        "peak error median / mean [cm] | mass within 10 cm | truth in 90 % HDR: end | "
        f"actions >= {HDR_FROM_S:.0f} s |\n|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['sensor']} | {'on' if r['inversion'] else 'off'} | "
            f"{r['logs']} | {100 * r['detected']:.0f} % | "
            f"{_fmt(r['corr_residual_step'], '+.2f')} | "
            f"{_fmt(r['corr_residual_change_step'], '+.2f')} | "
            f"{100 * r['peak_error_m_median']:.1f} / {100 * r['peak_error_m_mean']:.1f} | "
            f"{r['mass_10cm_median']:.2f} | {100 * r['truth_in_hdr90_final']:.0f} % | "
            f"{_fmt(r['truth_in_hdr90_actions'] and 100 * r['truth_in_hdr90_actions'], '.0f')}"
            " % |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path, help="trial logs (.mcap) with ground truth")
    ap.add_argument("--sigma", choices=("honest", "independent"), default="honest")
    ap.add_argument("--lag-steps", type=int, default=0, metavar="D")
    ap.add_argument("--window-mox", type=float, default=None, metavar="S")
    ap.add_argument("--window-ec", type=float, default=None, metavar="S")
    ap.add_argument("--json", type=Path, default=None, metavar="PATH")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    windows = {"mox": args.window_mox, "ec": args.window_ec}
    windows_s = {k: w for k, w in windows.items() if w is not None}
    rows = measure(args.logs, args.sigma, args.lag_steps, windows_s)
    print(table(rows))
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
