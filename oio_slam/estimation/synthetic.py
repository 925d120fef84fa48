"""Synthetic olfactory SLAM trials for tests and benchmarks (no plume simulator).

A fingertip sweeps back and forth along an arc (radius_m about the base z axis, radius
varying by radial_amplitude_m and height by z_amplitude_m: a pure circular arc leaves an exact
inversion ambiguity when the source strength is unknown, see multilateration.mirror_points),
reading RSSI from sources by the log-distance model with Gaussian noise; several sources add
in the concentration domain. As on an arm with absolute encoders, each step's
forward-kinematics pose is the true pose with independent Gaussian noise
(odo_*_sigma), Step.world_T_ee is that pose and the odometry is the motion between
consecutive ones (covariance twice the per-pose one): it does not drift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np

from oio_slam.errors import ConfigError
from oio_slam.estimation.config import Isam2Config, LandmarkInitConfig, PriorConfig
from oio_slam.models.rssi import RssiModel
from oio_slam.types import Observation, Odometry, Step


@dataclass(frozen=True, kw_only=True, slots=True)
class SyntheticTrialConfig:
    """sources_m (K, 3) [m] and strengths_db (K,) [dB]; the first source is the target."""

    n_steps: int = 30
    dt_s: float = 1.0
    radius_m: float = 0.3
    height_m: float = 0.2
    z_amplitude_m: float = 0.15
    radial_amplitude_m: float = 0.08
    sweep_rad: float = 1.2
    sweep_period_s: float = 30.0
    sources_m: tuple[tuple[float, float, float], ...] = ((0.35, 0.05, 0.12),)
    strengths_db: tuple[float, ...] = (-10.0,)
    calibrated_strength_db: float = -10.0
    path_loss_n: float = 1.5
    rssi_sigma_db: float = 2.0
    # AR(1) coefficient of the rssi noise along the reading stream (every sensor, in order;
    # stationary 1-sigma rssi_sigma_db); 0: independent readings
    rssi_ar1_phi: float = 0.0
    # the rssi noise's growth with distance to the nearest source (RssiModel.sigma_at, with
    # rssi_sigma_db the far sigma): its sigma at the source [dB] (0: constant) and length [m]
    rssi_sigma_near_db: float = 0.0
    rssi_sigma_length_m: float = 0.1
    odo_rot_sigma_rad: float = 1e-3
    odo_trans_sigma_m: float = 1e-3
    ee_T_sensor: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.10), (0.0, 0.02, 0.10))

    def __post_init__(self) -> None:
        if self.n_steps < 1 or self.dt_s <= 0 or self.rssi_sigma_db <= 0:
            raise ConfigError("synthetic trial: n_steps >= 1, dt_s > 0, rssi_sigma_db > 0")
        if len(self.sources_m) != len(self.strengths_db) or not self.sources_m:
            raise ConfigError("synthetic trial: one strength per source, at least one source")
        if not 0.0 <= self.rssi_ar1_phi < 1.0:
            raise ConfigError("synthetic trial: rssi_ar1_phi must be in [0, 1)")
        if self.rssi_sigma_near_db > 0.0 and self.rssi_ar1_phi > 0.0:
            raise ConfigError("synthetic trial: rssi_sigma_near_db needs rssi_ar1_phi = 0")


@dataclass(frozen=True, slots=True)
class SyntheticTrial:
    steps: tuple[Step, ...]
    sources_m: np.ndarray  # (K, 3) [m]
    true_world_T_ee: tuple[gtsam.Pose3, ...] = field(default_factory=tuple)


def _true_pose(cfg: SyntheticTrialConfig, t: float) -> gtsam.Pose3:
    phi = cfg.sweep_rad * math.sin(2.0 * math.pi * t / cfg.sweep_period_s)
    z = cfg.height_m + cfg.z_amplitude_m * math.sin(2.0 * math.pi * t / (0.5 * cfg.sweep_period_s))
    rad = cfg.radius_m + cfg.radial_amplitude_m * math.sin(
        2.0 * math.pi * t / (cfg.sweep_period_s / 3.0)
    )
    p = np.array([rad * math.cos(phi), rad * math.sin(phi), z])
    return gtsam.Pose3(gtsam.Rot3.Rz(phi), p)


def rssi_model(cfg: SyntheticTrialConfig) -> RssiModel:
    """The trial's RSSI model: calibrated strength, n and sigma, a 1 mm clamp, no near field
    and no detection level (ranges are not capped in practice: max_range_m 1 km); the
    noise's growth with distance when the trial has one."""
    return RssiModel(
        a_db=cfg.calibrated_strength_db,
        n=cfg.path_loss_n,
        sigma_db=cfg.rssi_sigma_db,
        min_range_m=1e-3,
        max_range_m=1e3,
        sigma_near_db=cfg.rssi_sigma_near_db,
        sigma_length_m=cfg.rssi_sigma_length_m,
    )


def make_trial(cfg: SyntheticTrialConfig, rng: np.random.Generator) -> SyntheticTrial:
    """Draw one trial; every random number comes from rng."""
    model = rssi_model(cfg)
    src = np.array(cfg.sources_m, dtype=np.float64)
    strengths = np.array(cfg.strengths_db, dtype=np.float64)
    mounts = [gtsam.Pose3(gtsam.Rot3(), np.array(m, dtype=np.float64)) for m in cfg.ee_T_sensor]
    sig = np.array([cfg.odo_rot_sigma_rad] * 3 + [cfg.odo_trans_sigma_m] * 3)
    cov = np.diag(2.0 * sig**2)
    steps, truth = [], []
    prev_fk = None
    phi = cfg.rssi_ar1_phi
    noise_db: float | None = None  # the AR(1) noise of the previous reading
    for k in range(cfg.n_steps):
        t = k * cfg.dt_s
        pose = _true_pose(cfg, t)
        truth.append(pose)
        fk = pose.retract(rng.normal(0.0, 1.0, 6) * sig)
        odo: Odometry | None = (
            None if prev_fk is None else Odometry(t - cfg.dt_s, t, prev_fk.between(fk), cov)
        )
        prev_fk = fk
        obs = []
        for i, m in enumerate(mounts):
            p = pose.compose(m).translation()
            # the sources add in the concentration domain
            lin = np.sum(10.0 ** (model.predict(np.linalg.norm(src - p, axis=1), strengths) / 10.0))
            if model.heteroscedastic:
                v = rng.normal(0.0, model.sigma_at(float(np.min(np.linalg.norm(src - p, axis=1)))))
            elif phi == 0.0:
                v = rng.normal(0.0, cfg.rssi_sigma_db)
            elif noise_db is None:
                v = noise_db = rng.normal(0.0, cfg.rssi_sigma_db)
            else:
                w = rng.normal(0.0, cfg.rssi_sigma_db * math.sqrt(1.0 - phi * phi))
                v = noise_db = phi * noise_db + w
            rssi = 10.0 * math.log10(lin) + v
            rng_est = model.range_from_rssi(rssi)
            obs.append(
                Observation(
                    t_s=t,
                    sensor_id=i,
                    rssi=rssi,
                    range_m=rng_est.range_m,
                    range_sigma_m=rng_est.sigma_m,
                    bout=False,
                    value=10.0 ** (rssi / 10.0),
                    warm=True,
                    # drawn with the settled sigma: an instantaneous, lag-free sensor
                    still_s=math.inf,
                )
            )
        steps.append(Step(k=k, t_s=t, world_T_ee=fk, odometry=odo, observations=tuple(obs)))
    return SyntheticTrial(tuple(steps), src, tuple(truth))


def estimator_config_kwargs(cfg: SyntheticTrialConfig) -> dict:
    """The EstimatorConfig fields that must match this trial (its RSSI model and mounts), and
    the settings its measured figures were taken with: Gauss-Newton iSAM2 steps, no FK pose
    priors and a 0.10 m initialisation gate (a short sweep of independent readings is
    observable early; a plume trial's defaults wait for honest covariances)."""
    return {
        "rssi": rssi_model(cfg),
        "mounts": tuple(gtsam.Pose3(gtsam.Rot3(), np.array(m)) for m in cfg.ee_T_sensor),
        "priors": PriorConfig(fk_trans_sigma_m=None, fk_rot_sigma_rad=None),
        "init": LandmarkInitConfig(max_sigma_m=0.10),
        "isam2": Isam2Config(optimizer="gauss_newton"),
    }


def arc_sources(n_sources: int, spread_rad: float, *, n_steps: int = 300) -> SyntheticTrialConfig:
    """A multi-source trial whose summed fit is near-Gaussian: n_sources on an arc 0.36 m from
    the base at azimuths spread over +-spread_rad, inside the sweep (heights alternating 0.27 /
    0.32 m), strengths -10, -11, ... dB, 1 dB readings, and the sweep's period incommensurate
    with its 1 s steps (at the default 30 s period the path repeats every 30 steps)."""
    phis = np.linspace(-spread_rad, spread_rad, n_sources)
    return SyntheticTrialConfig(
        n_steps=n_steps,
        rssi_sigma_db=1.0,
        radius_m=0.33,
        radial_amplitude_m=0.12,
        sweep_period_s=31.7,
        sources_m=tuple(
            (0.36 * math.cos(p), 0.36 * math.sin(p), 0.27 + 0.05 * (q % 2))
            for q, p in enumerate(phis)
        ),
        strengths_db=tuple(-10.0 - j for j in range(n_sources)),
    )


def summed_batch_problem(cfg: SyntheticTrialConfig, seed: int, *, pose_sigma_scale: float = 1.0):
    """The trial of seed (readings summed in concentration) as a
    :class:`oio_slam.estimation.batch_solver.BatchProblem`: a prior at every forward-kinematics
    pose with the trial's pose noise (times pose_sigma_scale), no odometry (the synthetic
    odometry is the difference of those same poses: it would count them twice), each reading
    on its nearest true source, landmarks started 3 cm and 2 dB off the truth with loose priors
    there. Returns (the problem, the true sources (K, 3) [m])."""
    from oio_slam.estimation.batch_solver import (
        BatchProblem,
        LandmarkPriors,
        OdometryChain,
        PosePriors,
        RssiReadings,
    )

    rng = np.random.default_rng(seed)
    trial = make_trial(cfg, rng)
    poses = np.array([s.world_T_ee.matrix() for s in trial.steps])
    n = len(poses)
    sig = pose_sigma_scale * np.array([cfg.odo_rot_sigma_rad] * 3 + [cfg.odo_trans_sigma_m] * 3)
    mounts = np.array(
        [gtsam.Pose3(gtsam.Rot3(), np.array(m, dtype=np.float64)).matrix() for m in cfg.ee_T_sensor]
    )
    obs = [(s.k, o) for s in trial.steps for o in s.observations]
    rk = np.array([k for k, _ in obs])
    ri = np.array([o.sensor_id for _, o in obs])
    src = trial.sources_m
    sensors = np.einsum("rab,rb->ra", poses[rk, :3, :3], mounts[ri, :3, 3]) + poses[rk, :3, 3]
    rj = np.argmin(np.linalg.norm(sensors[:, None, :] - src[None, :, :], axis=2), axis=1)
    lm0 = src + rng.normal(0.0, 0.03, src.shape)
    a0 = np.array(cfg.strengths_db) + rng.normal(0.0, 2.0, len(src))
    prob = BatchProblem(
        world_T_ee=poses,
        pose_priors=PosePriors(np.arange(n), poses, np.repeat(np.diag(sig**2)[None], n, 0)),
        odometry=OdometryChain(np.zeros((0, 2)), np.zeros((0, 4, 4)), np.zeros((0, 6, 6))),
        readings=RssiReadings(
            rk, rj, ri, np.array([o.rssi for _, o in obs]), np.array([o.still_s for _, o in obs])
        ),
        ee_T_sensor=mounts,
        landmarks_m=lm0,
        strengths_db=a0,
        landmark_priors=LandmarkPriors(lm0, np.ones(len(src)), a0, np.full(len(src), 10.0)),
        model=rssi_model(cfg),
    )
    return prob, src
