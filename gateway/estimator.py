"""The nacelle estimator: every vision pose of a job fused into one estimate of the true nacelle.

The nacelle does not move. The plan believes it at the calibrated A_T_B (eq. 8); it really is at
A_T_B E, E being the calibration error, the same for every image of the job. E is five numbers,
x = [dx, dy, dz (mm, in B), pitch, yaw (deg)], E = [RotZ(yaw) RotY(pitch), (dx, dy, dz)], as
`cellgate.demo.plant.CalibrationError`: roll about the engine axis can neither be measured from a
rotationally symmetric target nor corrected by the platform.

An observation is the target pose A_p the plan commanded at the image's stamp (frame A) and what
the camera measured in the true frame B: the target centre p_m and the engine axis's pitch and yaw,
with their 1-sigma uncertainties. Its model is B_m = E^-1 A_T_B^-1 A_p. The estimate is the
weighted least-squares fit of x over the job's accepted observations (Gauss-Newton, a handful of
iterations on 5 unknowns), with a weak prior at E = I (correction.prior_mm / prior_deg, 1 sigma)
so it is defined from the first image on; its covariance is the inverse of the normal matrix.

Outliers are refused by a chi-square test of the innovation against the current estimate
(Mahalanobis distance with the estimate's and the observation's covariance, 5 degrees of freedom,
correction.outlier_p). Until correction.min_poses observations agree, nothing is trusted: after
each fit the observation that disagrees most with it is dropped (and counted) while it fails the
same test, so one wrong early detection cannot capture the estimate.

Pure math: no clock, no Zenoh, no CAN.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from gateway.trajectory.path import homogeneous

DOF = 5


@dataclass(frozen=True, eq=False)
class Observation:
    """One vision pose against the pose the plan commanded at its stamp."""

    stamp: float
    A_p: np.ndarray
    """Commanded target pose in A at the stamp (4x4)."""
    z: np.ndarray
    """Measured [x, y, z (mm, true B), pitch, yaw (deg)] of the target."""
    sigma: np.ndarray
    """1-sigma of z (same units)."""


def error_transform(x) -> np.ndarray:
    """E (4x4) of the parameter vector x = [dx, dy, dz, pitch, yaw]."""
    rot = Rotation.from_euler("ZY", [x[4], x[3]], degrees=True)
    return homogeneous(rot, x[:3])


def error_params(E: np.ndarray) -> np.ndarray:
    """x of E (the inverse of error_transform; a roll, which an E of x never has, is dropped)."""
    yaw, pitch, _roll = Rotation.from_matrix(E[:3, :3]).as_euler("ZYX", degrees=True)
    return np.array([*E[:3, 3], pitch, yaw])


def predict(x: np.ndarray, Binv_A_p: np.ndarray) -> np.ndarray:
    """Predicted measurements (N, 5) for parameters x of poses B_cal = A_T_B^-1 A_p (N, 4, 4)."""
    return predict_many(np.asarray(x, float)[None], Binv_A_p)[0]


def predict_many(X: np.ndarray, Binv_A_p: np.ndarray) -> np.ndarray:
    """predict for K parameter vectors X (K, 5) at once: (K, N, 5). One call, whatever K: the fit's
    cost is the calls' overhead, not N, and the daemon fuses poses beside the real-time loop."""
    n = len(Binv_A_p)
    R_T = Rotation.from_euler("ZY", X[:, [4, 3]], degrees=True).as_matrix().transpose(0, 2, 1)
    # only the target's axis (column 0) and centre (column 3) of E^-1 B_cal are measured: one
    # (K, 3, 3) @ (3, 2N) product instead of K * N 4x4 products
    V = np.concatenate([Binv_A_p[:, :3, 0], Binv_A_p[:, :3, 3]]).T
    M = R_T @ V
    d = M[:, :, :n]
    centre = M[:, :, n:] - (R_T @ X[:, :3, None])
    pitch = np.degrees(-np.arcsin(np.clip(d[:, 2], -1.0, 1.0)))
    yaw = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    return np.concatenate([centre.transpose(0, 2, 1), pitch[..., None], yaw[..., None]], axis=-1)


def residual(z: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """predicted - z, the yaw difference wrapped to [-180, 180)."""
    r = predicted - z
    r[..., 4] = (r[..., 4] + 180.0) % 360.0 - 180.0
    return r


@dataclass
class NacelleEstimator:
    """Fuses observations of one job (see the module docstring)."""

    B_inv: np.ndarray
    """A_T_B^-1, the calibrated nacelle frame's inverse."""
    prior_sigma: np.ndarray
    """1-sigma of the prior on x (E = I)."""
    gate: float
    """Chi-square threshold of the innovation (5 dof)."""
    min_poses: int = 3
    x: np.ndarray = field(default_factory=lambda: np.zeros(DOF))
    P: np.ndarray | None = None
    observations: list[Observation] = field(default_factory=list)
    refused: int = 0
    _stacked: tuple | None = field(default=None, init=False, repr=False)
    """(B_cal (N, 4, 4), z, sigma) of `observations`, kept row for row with them: stacking the list
    again on every pose cost a third of a fit at a job's 600 poses."""

    @classmethod
    def for_config(cls, A_T_B: np.ndarray, correction_cfg) -> NacelleEstimator:
        c = correction_cfg
        prior = np.array([c.prior_mm] * 3 + [c.prior_deg] * 2)
        return cls(np.linalg.inv(A_T_B), prior, float(chi2.ppf(1.0 - c.outlier_p, DOF)), c.min_poses)

    def __post_init__(self) -> None:
        if self.P is None:
            self.P = np.diag(self.prior_sigma**2)

    @property
    def trusted(self) -> bool:
        """Enough agreeing observations for the estimate to steer the plan."""
        return len(self.observations) >= self.min_poses

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.diag(self.P))

    def transform(self) -> np.ndarray:
        """The estimated E (4x4)."""
        return error_transform(self.x)

    def nis(self, obs: Observation) -> float:
        """Normalized innovation squared of `obs` against the current estimate."""
        B = self.B_inv @ obs.A_p
        predicted, H = self._model(self.x, B[None])
        r = residual(obs.z, predicted[0])
        H = H[0]
        S = H @ self.P @ H.T + np.diag(obs.sigma**2)
        return float(r @ np.linalg.solve(S, r))

    def add(self, obs: Observation) -> str | None:
        """Fuse `obs`; None if accepted, else why it was refused (one line)."""
        if not (np.isfinite(obs.z).all() and np.isfinite(obs.sigma).all() and (obs.sigma > 0).all()):
            return "invalid: non-finite or non-positive value or sigma"
        if self.trusted:
            d2 = self.nis(obs)
            if d2 > self.gate:
                self.refused += 1
                return f"outlier: innovation chi2 {d2:.1f} > {self.gate:.1f} against the nacelle estimate"
        self.observations.append(obs)
        if self._stacked is not None:
            row = (self.B_inv @ obs.A_p, obs.z, obs.sigma)
            self._stacked = tuple(np.concatenate([a, r[None]]) for a, r in zip(self._stacked, row))
        self._fit()
        dropped = self._drop_outliers()
        if not any(o is obs for o in self.observations):
            return dropped
        return None

    def _drop_outliers(self) -> str | None:
        """While it disagrees with the fit of the others, drop the worst observation."""
        reason = None
        while len(self.observations) > 1:
            B, z, sig = self._arrays()
            r = residual(z, predict(self.x, B)) / sig
            d2 = (r**2).sum(axis=1)
            worst = int(np.argmax(d2))
            if d2[worst] <= self.gate:
                break
            del self.observations[worst]
            self._stacked = tuple(np.delete(a, worst, axis=0) for a in self._stacked)
            self.refused += 1
            reason = f"outlier: chi2 {d2[worst]:.1f} > {self.gate:.1f} against the fit of the others"
            self._fit()
        return reason

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._stacked is None:
            obs = self.observations
            B = self.B_inv @ np.stack([o.A_p for o in obs])
            self._stacked = B, np.stack([o.z for o in obs]), np.stack([o.sigma for o in obs])
        return self._stacked

    def _fit(self, iterations: int = 4) -> None:
        B, z, sig = self._arrays()
        x = self.x.copy()
        w = 1.0 / sig.reshape(-1)
        prior_w = 1.0 / self.prior_sigma
        for _ in range(iterations):
            predicted, J = self._model(x, B)
            r = residual(z, predicted).reshape(-1) * w
            J = J.reshape(-1, DOF) * w[:, None]
            A = J.T @ J + np.diag(prior_w**2)
            g = J.T @ r + prior_w**2 * x
            step = np.linalg.solve(A, g)
            x -= step
            if np.abs(step).max() < 1e-9:
                break
        self.x = x
        J = self._model(x, B)[1].reshape(-1, DOF) * w[:, None]
        self.P = np.linalg.inv(J.T @ J + np.diag(prior_w**2))

    @staticmethod
    def _model(x: np.ndarray, B: np.ndarray, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        """(predict (N, 5), d predict / d x (N, 5, 5) by central differences: the model is smooth
        and tiny) in one batched evaluation."""
        steps = h * np.eye(DOF)
        out = predict_many(np.vstack([x, x - steps, x + steps]), B)
        J = residual(out[1 : DOF + 1], out[DOF + 1 :]) / (2 * h)  # (5, N, 5): k, n, component
        return out[0], J.transpose(1, 2, 0)


def default_sigma(range_mm: float) -> np.ndarray:
    """1-sigma of a vision pose without its own uncertainty: a range-dependent model, in the order
    of x: [axial x, lateral y, lateral z (mm), pitch, yaw (deg)] (the camera looks along -X_B).

    Measured on the project's vision bench at 0.5-2 m (about 0.02 deg tilt, 2 um lateral and 60 um
    axial at 1-2 m) and in the demo at 2.5-4 m (tracking 0.1-0.9 deg off): errors grow with the
    square of the range (the rings shrink in the image as 1/range, their edge positions keep their
    noise). Conservative on purpose: an optimistic sigma would make the outlier test refuse good
    images and the estimate overconfident. A share of it (correction.model_floor) is the model
    error floor under a pose's own sigma.
    """
    k = max(range_mm, 300.0) / 1000.0
    return np.array([0.06, 0.01, 0.01, 0.03, 0.03]) * k * k
