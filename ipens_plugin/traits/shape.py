"""Noise level and shape priors for noisy organ clouds.

- `estimate_noise`: the scatter of points about their local surface, from local quadric fits.
- `fit_ellipsoid_noisy`: an ellipsoid fitted to a surface cloud blurred by isotropic noise, by
  the method of moments (the grain's shape prior; the noise comes out of the fit itself).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from ipens_plugin.traits.volume import TraitError


def estimate_noise(points: np.ndarray, k: int = 30, max_k: int = 400, n_probe: int = 2000,
                   seed: int = 0) -> float:
    """Noise sigma (per coordinate) of a sampled surface: the scatter of points about their local quadric.

    Each probe's k nearest neighbours get the least-squares height field h = quadric(x, y) in their PCA
    frame; the residual variance is about sigma^2 (k - 6) / k (six coefficients fitted). A quadric, not a
    plane: a plane's residual also holds the curvature, (r^2 / 8R)^2 for a patch of radius r, and r grows
    as the sampling thins, so on real maize leaves at half their points the plane read sigma 41 % higher
    (and the smoothing patch and mesh edge that follow sigma changed with it). A patch of radius
    comparable to sigma cannot tell jitter from surface and under-reads, so k grows until the patch
    radius is at least 5 sigma (at most `max_k`), checked on up to `n_probe` points. The median over
    probes (scaled to the mean) keeps rims and creases from setting it.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 8:
        raise TraitError(f"too few points for a noise estimate ({len(pts)})")
    probes = pts
    if len(pts) > n_probe:
        probes = pts[np.random.default_rng(seed).choice(len(pts), n_probe, replace=False)]
    tree = cKDTree(pts)
    k = min(k, len(pts))
    sigma = 0.0
    for _ in range(4):
        dist, idx = tree.query(probes, k=k)
        nb = pts[idx]
        centred = nb - nb.mean(axis=1, keepdims=True)
        _, evecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
        local = np.einsum("nki,nij->nkj", centred, evecs)  # columns: normal, then the two tangents
        h, x, y = local[..., 0], local[..., 1], local[..., 2]
        design = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)
        gram = np.einsum("nki,nkj->nij", design, design) + 1e-12 * np.eye(6)
        coef = np.linalg.solve(gram, np.einsum("nki,nk->ni", design, h))
        residual = h - np.einsum("nki,ni->nk", design, coef)
        dof = max(k - 6, 1)
        sigma = float(np.sqrt(np.median((residual ** 2).sum(axis=1) / dof) * NOISE_MEDIAN_TO_MEAN))
        radius = float(np.median(dist[:, -1]))
        if radius >= 5.0 * sigma or k >= min(max_k, len(pts)):
            break
        k = int(min(max_k, len(pts), np.ceil(k * (5.0 * sigma / max(radius, 1e-12)) ** 2)))
    return sigma


NOISE_MEDIAN_TO_MEAN = 1.12
"""Mean / median of the per-patch residual variance (over k - 6) for Gaussian jitter (measured 0.93 to 1.16 on jittered
planes and cylinders of radius 3, 25 to 400 points per unit area, sigma 0.01 to 0.1; the larger values where the patch
had to grow to 5 sigma; tests/test_traits.py checks the recovered sigma)."""


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


_SPHERE = _fibonacci_sphere(3000)


def _surface_moments(semi: np.ndarray):
    """(E[s_i^2], E[s_i^4]) per axis of points spread uniformly by area on the ellipsoid of semi-axes `semi`."""
    s = _SPHERE * semi
    w = np.sqrt(((_SPHERE / semi) ** 2).sum(axis=1))  # area element of the map from the unit sphere
    w = w / w.sum()
    s2 = s * s
    return w @ s2, w @ (s2 * s2)


@dataclass(frozen=True)
class EllipsoidFit:
    semi_axes: np.ndarray
    """[3] semi-axes, largest first (dataset units)."""
    sigma: float
    """Estimated isotropic noise (standard deviation per coordinate)."""
    centre: np.ndarray
    axes: np.ndarray
    """[3, 3] rows: the axis directions."""
    residual: float
    """RMS relative misfit of the six moments (0 for a perfect ellipsoid surface plus Gaussian noise)."""

    @property
    def volume(self) -> float:
        return float(4.0 / 3.0 * np.pi * np.prod(self.semi_axes))


def fit_ellipsoid_noisy(points: np.ndarray) -> EllipsoidFit:
    """Ellipsoid and noise level from the 2nd and 4th moments of a surface cloud along its principal axes.

    Model: points = area-uniform samples of the ellipsoid + N(0, sigma^2 I). Along axis i the
    moments are m2 = S2 + sigma^2 and m4 = S4 + 6 sigma^2 S2 + 3 sigma^4 (S2, S4 those of the
    clean surface); three axes give six equations for (a, b, c, sigma). Even moments about the
    centre do not change when one side of a centrally symmetric shape loses points, so a
    one-sided drop leaves the fit nearly unbiased; the centre is the centroid, which such a drop
    moves by a few percent of the length (on generated grains it beat the midpoint of the 2-98 %
    extents and the coordinate-wise median). The thin axis carries the error: with sigma near the
    grain's half-thickness, c^2 is a small difference of two large terms, so a few hundred points
    give tens of percent (20 % even with sigma known); tens of thousands give a few percent.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 20:
        raise TraitError(f"too few points for an ellipsoid fit ({len(pts)})")
    centre = pts.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((pts - centre).T))
    axes = evecs[:, ::-1].T
    if evals[0] <= 0 or evals[0] / evals[-1] < 1e-8:
        raise TraitError("degenerate shape (flat or collinear points), no ellipsoid")
    x = (pts - centre) @ axes.T
    m2 = (x ** 2).mean(axis=0)
    m4 = (x ** 4).mean(axis=0)

    def residuals(theta: np.ndarray) -> np.ndarray:
        semi, sig2 = np.exp(theta[:3]), np.exp(2 * theta[3])
        s2, s4 = _surface_moments(semi)
        return np.concatenate([(s2 + sig2) / m2 - 1.0, (s4 + 6 * sig2 * s2 + 3 * sig2 ** 2) / m4 - 1.0])

    start = np.log(np.concatenate([np.sqrt(3.0 * m2), [0.1 * np.sqrt(m2.min())]]))
    fit = least_squares(residuals, start)
    semi = np.exp(fit.x[:3])
    order = np.argsort(semi)[::-1]
    return EllipsoidFit(semi_axes=semi[order], sigma=float(np.exp(fit.x[3])), centre=centre, axes=axes[order],
                        residual=float(np.sqrt(np.mean(fit.fun ** 2))))
