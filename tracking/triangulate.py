"""Two-view triangulation with nonlinear refinement, residuals and 3D covariance.

A private, vectorised version (calibration's camera group offers one too; this one also
propagates each detection's 2D covariance to a 3D covariance, which tracking needs):

1. linear: the midpoint of the two undistorted rays' closest approach;
2. refinement: Gauss-Newton on the weighted reprojection error through the full camera
   model (distortion included), all points at once;
3. covariance: ``(J^T W J)^-1`` with ``W`` the inverse 2D covariances of the detections
   (first-order propagation of the detection noise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.camera import Camera


@dataclass(frozen=True)
class Triangulation:
    """Triangulated points.

    Attributes
    ----------
    X : (N, 3) points, mm, in the cameras' world frame (NaN if a view is missing).
    cov : (N, 3, 3) covariances, mm^2.
    residual_px : (N,) RMS reprojection residual over the 4 image coordinates, px.
    residual_uv : (N, 2, 2) residual (observed - projected) per camera, px.
    """

    X: np.ndarray
    cov: np.ndarray
    residual_px: np.ndarray
    residual_uv: np.ndarray


def midpoint(cam_a: Camera, uv_a: np.ndarray, cam_b: Camera, uv_b: np.ndarray) -> np.ndarray:
    """Midpoint of the closest approach of the two rays through ``uv_a``, ``uv_b`` (N, 2)."""
    oa, da = cam_a.rays(uv_a)
    ob, db = cam_b.rays(uv_b)
    w0 = oa - ob
    a = (da * da).sum(-1)
    b = (da * db).sum(-1)
    c = (db * db).sum(-1)
    d = (da * w0).sum(-1)
    e = (db * w0).sum(-1)
    den = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * e - c * d) / den
        t = (a * e - b * d) / den
    return 0.5 * ((oa + s[..., None] * da) + (ob + t[..., None] * db))


def _jac(cam: Camera, X: np.ndarray, eps: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Projection (N, 2) and its Jacobian (N, 2, 3) by central differences (mm)."""
    uv = cam.project(X)
    J = np.empty(X.shape[:-1] + (2, 3))
    for k in range(3):
        dX = np.zeros(3)
        dX[k] = eps
        J[..., k] = (cam.project(X + dX) - cam.project(X - dX)) / (2 * eps)
    return uv, J


def triangulate(cameras: tuple[Camera, Camera], uv: np.ndarray, cov2d: np.ndarray | None = None,
                sigma_px: float = 0.05, iterations: int = 5) -> Triangulation:
    """Triangulate points seen by two cameras.

    Parameters
    ----------
    cameras : (left, right).
    uv : (2, N, 2) pixel coordinates per camera; NaN marks a missing view.
    cov2d : (2, N, 2, 2) detection covariances, px^2 (isotropic ``sigma_px`` if None or NaN).
    sigma_px : fallback detection sigma, px.

    Returns
    -------
    Triangulation with X (N, 3) mm in the cameras' world frame.
    """
    uv = np.asarray(uv, float)
    n = uv.shape[1]
    if cov2d is None:
        cov2d = np.broadcast_to(np.eye(2) * sigma_px ** 2, (2, n, 2, 2)).copy()
    cov2d = np.array(cov2d, float)
    badc = ~np.isfinite(cov2d).all((-1, -2))
    cov2d[badc] = np.eye(2) * sigma_px ** 2
    # Guard against degenerate (near-singular) fit covariances.
    cov2d = cov2d + np.eye(2) * 1e-8
    W = np.linalg.inv(cov2d)  # (2, N, 2, 2)
    valid = np.isfinite(uv).all((0, 2))
    X = np.full((n, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    res_uv = np.full((n, 2, 2), np.nan)
    res = np.full(n, np.nan)
    if not valid.any():
        return Triangulation(X, cov, res, res_uv)
    ua, ub = uv[0, valid], uv[1, valid]
    Xv = midpoint(cameras[0], ua, cameras[1], ub)
    Wv = W[:, valid]
    for _ in range(iterations):
        H = np.zeros((len(Xv), 3, 3))
        g = np.zeros((len(Xv), 3))
        for c, (cam, obs) in enumerate(zip(cameras, (ua, ub))):
            p, J = _jac(cam, Xv)
            r = obs - p
            WJ = Wv[c] @ J
            H += np.einsum("nki,nkj->nij", J, WJ)
            g += np.einsum("nki,nk->ni", WJ, r)
        step = np.linalg.solve(H, g[..., None])[..., 0]
        Xv = Xv + step
        if np.nanmax(np.abs(step), initial=0.0) < 1e-9:
            break
    H = np.zeros((len(Xv), 3, 3))
    rr = np.zeros((len(Xv), 2, 2))
    for c, (cam, obs) in enumerate(zip(cameras, (ua, ub))):
        p, J = _jac(cam, Xv)
        rr[:, c] = obs - p
        H += np.einsum("nki,nkj->nij", J, Wv[c] @ J)
    X[valid] = Xv
    cov[valid] = np.linalg.inv(H)
    res_uv[valid] = rr
    res[valid] = np.sqrt((rr ** 2).mean((1, 2)))
    return Triangulation(X, cov, res, res_uv)
