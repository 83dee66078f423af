"""Pose conventions, similarity alignment, orbit fitting and metric scale for the capture rig.

Conventions (names say which one a matrix is in):
- COLMAP gives `cam_from_world` (world-to-camera) in the OpenCV camera convention:
  x right, y down, the camera looks along +z.
- nerfstudio's transforms.json wants `transform_matrix` = camera-to-world in the OpenGL
  convention: x right, y up, the camera looks along -z.
The two camera conventions differ by a rotation of pi about the camera x axis, i.e. the
camera's y and z axes are flipped: c2w_gl = inverse(w2c_cv) @ diag(1, -1, -1, 1).
The world frame itself is left untouched by that conversion; `orbit_frame` then chooses a
world frame of our own (see its docstring).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplying a camera-to-world matrix by this flips its camera y and z axes (OpenCV <-> OpenGL)."""


def w2c_cv_to_c2w_gl(w2c_cv: np.ndarray) -> np.ndarray:
    """[..., 3|4, 4] world-to-camera (OpenCV camera axes) -> [..., 4, 4] camera-to-world (OpenGL camera axes)."""
    w2c = np.asarray(w2c_cv, dtype=np.float64)
    rot, t = w2c[..., :3, :3], w2c[..., :3, 3]
    c2w = np.zeros(w2c.shape[:-2] + (4, 4))
    c2w[..., :3, :3] = np.swapaxes(rot, -1, -2)
    c2w[..., :3, 3] = -np.einsum("...ji,...j->...i", rot, t)
    c2w[..., 3, 3] = 1.0
    return c2w @ CV_TO_GL


def c2w_gl_to_w2c_cv(c2w_gl: np.ndarray) -> np.ndarray:
    """Inverse of `w2c_cv_to_c2w_gl`: [..., 4, 4] camera-to-world OpenGL -> [..., 4, 4] world-to-camera OpenCV."""
    c2w_cv = np.asarray(c2w_gl, dtype=np.float64) @ CV_TO_GL
    return np.linalg.inv(c2w_cv)


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """Angle in degrees of the relative rotation r_a^T r_b, for [..., 3, 3] stacks.

    atan2 of the sine (half the norm of the antisymmetric part's axis vector) and the cosine ((trace - 1) / 2):
    arccos of the cosine alone cannot tell angles under ~1e-6 deg from one rounding step of the trace."""
    rel = np.swapaxes(r_a, -1, -2) @ r_b
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    axis = np.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]], -1)
    return np.degrees(np.arctan2(np.linalg.norm(axis, axis=-1) / 2.0, cos))


@dataclass(frozen=True)
class Similarity:
    """x -> scale * rotation @ x + translation."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        """Map [N, 3] points."""
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation

    def apply_c2w(self, c2w: np.ndarray) -> np.ndarray:
        """Map [N, 4, 4] camera-to-world matrices (either camera convention); rotations stay orthonormal."""
        out = np.array(c2w, dtype=np.float64, copy=True)
        out[..., :3, :3] = self.rotation @ out[..., :3, :3]
        out[..., :3, 3] = self.apply_points(out[..., :3, 3])
        return out


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Similarity:
    """Least-squares similarity with dst ~ s R src + t (Umeyama 1991), for [N, 3] point sets, N >= 3."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"umeyama: need two [N, 3] arrays with N >= 3, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rot = u @ sign @ vt
    var_s = (xs**2).sum() / len(src)
    scale = float(np.trace(np.diag(d) @ sign) / var_s) if with_scale else 1.0
    return Similarity(scale=scale, rotation=rot, translation=mu_d - scale * rot @ mu_s)


@dataclass(frozen=True)
class Circle3D:
    """A circle in space: centre, unit normal of its plane, radius; rms of the fit residuals (same units)."""

    centre: np.ndarray
    normal: np.ndarray
    radius: float
    rms: float


def fit_circle_3d(points: np.ndarray) -> Circle3D:
    """Fit a circle to [N, 3] points (N >= 3): plane by SVD, then an algebraic (Kasa) circle in the plane.

    Needs the points to span a real arc; a nearly straight track gives a huge radius, which the
    caller should reject.
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise ValueError(f"fit_circle_3d: need [N, 3] points with N >= 3, got {pts.shape}")
    mean = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - mean)
    e1, e2, normal = vt[0], vt[1], vt[2]
    uv = np.stack([(pts - mean) @ e1, (pts - mean) @ e2], axis=1)
    # x^2 + y^2 = 2 a x + 2 b y + c, with c = r^2 - a^2 - b^2.
    a_mat = np.column_stack([2 * uv[:, 0], 2 * uv[:, 1], np.ones(len(uv))])
    rhs = (uv**2).sum(1)
    (a, b, c), *_ = np.linalg.lstsq(a_mat, rhs, rcond=None)
    radius = float(np.sqrt(max(c + a * a + b * b, 0.0)))
    centre = mean + a * e1 + b * e2
    in_plane = np.linalg.norm(uv - [a, b], axis=1) - radius
    off_plane = (pts - mean) @ normal
    rms = float(np.sqrt(np.mean(in_plane**2 + off_plane**2)))
    return Circle3D(centre=centre, normal=normal / np.linalg.norm(normal), radius=radius, rms=rms)


def closest_point_on_axis_to_rays(
    axis_point: np.ndarray, axis_dir: np.ndarray, origins: np.ndarray, dirs: np.ndarray
) -> Tuple[np.ndarray, float]:
    """The point p = axis_point + s axis_dir minimising the summed squared distance to the rays; returns (p, s).

    Used to find where an orbit of cameras looks at on the orbit axis (the plant).
    """
    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # [N, 3, 3] projector orthogonal to each ray
    a = np.einsum("i,nij,j->", axis_dir, proj, axis_dir)
    b = np.einsum("i,nij,nj->", axis_dir, proj, origins - axis_point)
    s = float(b / a) if a > 1e-9 else 0.0
    return axis_point + s * axis_dir, s


def orbit_frame(c2w_gl: np.ndarray) -> Tuple[Similarity, Circle3D]:
    """A rigid world frame for an orbit of cameras, given their camera-to-world (OpenGL) matrices.

    - +z ("up") is the normal of the plane of the camera centres, signed so that the cameras'
      own up vectors (their +y in OpenGL) point along +z on average;
    - the origin is the point on the orbit axis (the circle's centre line) nearest to all optical
      axes, i.e. where the rig looks: the plant; if the optical axes are parallel to the axis the
      origin falls back to the circle centre;
    - +x points from the axis towards the first camera.
    Returns the rigid transform (scale 1) from the input world to that frame, and the fitted
    circle in the input world.
    """
    centres = c2w_gl[:, :3, 3]
    circle = fit_circle_3d(centres)
    up = circle.normal
    if np.sum(c2w_gl[:, :3, 1] @ up) < 0:
        up = -up
    forward = -c2w_gl[:, :3, 2]
    origin, _ = closest_point_on_axis_to_rays(circle.centre, up, centres, forward)
    x_axis = centres[0] - origin
    x_axis -= (x_axis @ up) * up
    if np.linalg.norm(x_axis) < 1e-12:
        x_axis = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(up, x_axis)
    rot = np.stack([x_axis, y_axis, up])  # rows: new axes expressed in the old world
    return Similarity(scale=1.0, rotation=rot, translation=-rot @ origin), circle


def depth_scale_ratio(sensor_depth: np.ndarray, sfm_depth: np.ndarray, min_samples: int = 50) -> Tuple[float, int]:
    """Metric scale as the median of sensor depth / SfM depth over valid samples; returns (scale, n_used).

    Samples where either depth is non-positive or not finite are ignored; the median keeps
    depth holes, flying pixels and mismatched keypoints from moving the answer.
    """
    s, m = np.asarray(sensor_depth, np.float64), np.asarray(sfm_depth, np.float64)
    ok = np.isfinite(s) & np.isfinite(m) & (s > 0) & (m > 0)
    n = int(ok.sum())
    if n < min_samples:
        raise ValueError(f"depth scale: only {n} keypoints with valid sensor depth (need {min_samples})")
    return float(np.median(s[ok] / m[ok])), n


def sample_depth(depth: np.ndarray, xy_px: np.ndarray) -> np.ndarray:
    """Depth at pixel positions [N, 2] (x right, y down; pixel centres at integer + 0.5) by nearest pixel; 0 outside."""
    h, w = depth.shape
    col = np.floor(xy_px[:, 0]).astype(np.int64)
    row = np.floor(xy_px[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.zeros(len(xy_px), dtype=np.float64)
    out[inside] = depth[row[inside], col[inside]]
    return out


@dataclass(frozen=True)
class PoseComparison:
    """Estimated vs true cameras after the best similarity (estimated -> true) on the camera centres."""

    rotation_error_deg: np.ndarray
    """[N] angle between aligned estimated and true camera orientations."""
    translation_error: np.ndarray
    """[N] distance between aligned and true centres, as a fraction of `radius`."""
    scale: float
    """Scale of the alignment: 1 when the estimate is already in the true units."""
    radius: float
    """Radius of the circle fitted to the true centres (the orbit radius)."""


def compare_poses(c2w_est: np.ndarray, c2w_true: np.ndarray) -> PoseComparison:
    """Compare [N, 4, 4] camera-to-world stacks (same camera convention, same order) up to a similarity."""
    sim = umeyama(c2w_est[:, :3, 3], c2w_true[:, :3, 3])
    aligned = sim.apply_c2w(c2w_est)
    radius = fit_circle_3d(c2w_true[:, :3, 3]).radius
    return PoseComparison(
        rotation_error_deg=rotation_angle_deg(aligned[:, :3, :3], c2w_true[:, :3, :3]),
        translation_error=np.linalg.norm(aligned[:, :3, 3] - c2w_true[:, :3, 3], axis=1) / radius,
        scale=sim.scale,
        radius=radius,
    )
