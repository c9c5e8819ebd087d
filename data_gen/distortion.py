"""Lens distortion of points (not images): radial-tangential (EuRoC) and equidistant (TUM-VI) models.

Pixel centres are at integer ``(x, y)`` (OpenCV's convention, DESIGN.md); normalised coordinates are
``K^-1 [u, v, 1]`` of the *undistorted* pinhole.  Both directions go through OpenCV:
``cv2.undistortPoints`` / ``cv2.fisheye.undistortPoints`` with tight termination criteria, since
OpenCV's default five iterations leave ~0.3 px on EuRoC's strong barrel distortion.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
from jaxtyping import Float

DistortionModel = Literal["none", "radtan", "equidistant"]

_ALIASES = {
    "none": "none",
    "": "none",
    "radtan": "radtan",
    "radial-tangential": "radtan",
    "plumb_bob": "radtan",
    "equidistant": "equidistant",
    "equi": "equidistant",
    "fisheye": "equidistant",
    "kannala-brandt": "equidistant",
}
# Far below float64 pixel noise: the iteration stops once a step moves a point by < 1e-14 (normalised).
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)


def canonical_distortion_model(name: str) -> DistortionModel:
    """``"radtan"``, ``"equidistant"`` or ``"none"`` for the names EuRoC, Kalibr, ROS and TUM-VI use."""
    key = str(name).strip().lower()
    if key not in _ALIASES:
        raise ValueError(f"unknown distortion model {name!r}; known: {sorted(set(_ALIASES) - {''})}")
    return _ALIASES[key]  # type: ignore[return-value]


def _coefficients(distortion: np.ndarray, model: DistortionModel) -> np.ndarray:
    d = np.asarray(distortion, np.float64).reshape(-1)
    if model == "equidistant" and len(d) != 4:
        raise ValueError(f"equidistant distortion needs 4 coefficients (k1..k4), got {len(d)}")
    if model == "radtan" and len(d) not in (4, 5, 8):
        raise ValueError(
            f"radial-tangential distortion needs 4, 5 or 8 coefficients (k1, k2, p1, p2, ...), got {len(d)}"
        )
    return d


def undistort_points(
    points: Float[np.ndarray, "N 2"],
    K: Float[np.ndarray, "3 3"],
    distortion: Float[np.ndarray, " D"],
    model: str,
    *,
    normalized: bool = False,
) -> Float[np.ndarray, "N 2"]:
    """Undistorted pixels (or, with ``normalized``, normalised coordinates) of distorted pixels ``points``."""
    model = canonical_distortion_model(model)
    pts = np.asarray(points, np.float64).reshape(-1, 1, 2)
    K = np.asarray(K, np.float64)
    if model == "none":
        x = cv2.undistortPoints(pts, K, None).reshape(-1, 2)
    elif model == "radtan":
        x = cv2.undistortPoints(
            pts, K, _coefficients(distortion, model), R=np.eye(3), P=np.eye(3), criteria=_CRITERIA
        ).reshape(-1, 2)
    else:
        x = cv2.fisheye.undistortPoints(
            pts, K, _coefficients(distortion, model), R=np.eye(3), P=np.eye(3), criteria=_CRITERIA
        ).reshape(-1, 2)
    if normalized:
        return x
    return x @ K[:2, :2].T + K[:2, 2]


def distort_points(
    normalized: Float[np.ndarray, "N 2"],
    K: Float[np.ndarray, "3 3"],
    distortion: Float[np.ndarray, " D"],
    model: str,
) -> Float[np.ndarray, "N 2"]:
    """Distorted pixels of undistorted normalised coordinates (the inverse of :func:`undistort_points`)."""
    model = canonical_distortion_model(model)
    x = np.asarray(normalized, np.float64).reshape(-1, 2)
    K = np.asarray(K, np.float64)
    if model == "equidistant":
        return cv2.fisheye.distortPoints(x[:, None], K, _coefficients(distortion, model)).reshape(-1, 2)
    d = np.zeros(4) if model == "none" else _coefficients(distortion, model)
    obj = np.concatenate([x, np.ones((len(x), 1))], 1)[:, None]
    pix, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, d)
    return pix.reshape(-1, 2)
