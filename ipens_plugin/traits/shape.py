"""Noise level and shape priors for noisy organ clouds.

- `estimate_noise`: the scatter of points about their local surface, from local quadric fits.
- `fit_ellipsoid_noisy`: an ellipsoid fitted to a surface cloud blurred by isotropic noise, by
  maximum likelihood (the grain's shape prior; the noise comes out of the fit itself, or is given: the
  plant's). The likelihood
  is written here (scipy's L-BFGS maximises it) because it needs per-component area weights, which the
  coherent-point-drift packages do not take; it beat the method of moments it replaced by 42 % -> 24 %
  median |volume error| on noisy generated grains (numbers in its docstring).
- `fit_shared_noise`: the one sigma several grains of a reconstruction share, from their summed profile likelihood,
  with its standard error.
- `fit_plant_grains`: the ellipsoids of a plant's grains under the plant's sigma, their axis ratios drawn towards the
  plant's mean shape (a hierarchical prior): one noisy grain cannot tell its thickness from the noise, its plant's
  grains together can.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import repeat
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np
from scipy.optimize import minimize, minimize_scalar
from scipy.spatial import cKDTree
from scipy.stats import chi2

from ipens_plugin.traits.volume import TraitError


def estimate_noise(points: np.ndarray, k: int = 30, max_k: int = 400, n_probe: int = 2000,
                   seed: int = 0) -> float:
    """Noise sigma (per coordinate) of a sampled surface: the scatter of points about their local quadric.

    Each probe's k nearest neighbours get the least-squares height field h = quadric(x, y) in their PCA
    frame; the residual sum is about sigma^2 (k - 6) (six coefficients fitted) times the share of the
    height variance that a ball of the patch's radius keeps (`ball_height_share`: a ball around a jittered
    probe favours points at the probe's own height, 10 % of the variance at a radius of 5 sigma, none on a clean
    surface). The median over probes, over that of a chi-squared variable of k - 6 degrees of freedom, keeps rims
    and creases from setting it. A quadric, not a plane: a plane's residual also holds the curvature,
    (r^2 / 8R)^2 for a patch of radius r, and r grows as the sampling thins, so on real maize leaves at half
    their points the plane read sigma 41 % higher (and the smoothing patch and mesh edge that follow sigma changed
    with it). A patch of radius comparable to sigma cannot tell jitter from surface, so k grows until the patch
    radius is at least 5 sigma (at most `max_k`), checked on up to `n_probe` points.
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
        variance = (residual ** 2).sum(axis=1) / chi2.median(dof)
        sigma = float(np.sqrt(np.median(variance)))
        for _ in range(NOISE_BALL_ITERATIONS):  # the kept share depends on sigma itself
            sigma = float(np.sqrt(np.median(variance / ball_height_share(dist[:, -1] / max(sigma, 1e-300)))))
        radius = float(np.median(dist[:, -1]))
        if radius >= 5.0 * sigma or k >= min(max_k, len(pts)):
            break
        k = int(min(max_k, len(pts), np.ceil(k * (5.0 * sigma / max(radius, 1e-12)) ** 2)))
    return sigma


NOISE_BALL_ITERATIONS = 4
"""Fixed-point rounds of sigma through the ball's kept share (the share moves by under 0.1 % after the second on planes)."""


@lru_cache(maxsize=1)
def _ball_height_table() -> Tuple[np.ndarray, np.ndarray]:
    """(log radius / sigma, kept share of the height variance) on a grid from 1 to 200, by quadrature."""
    radii = np.geomspace(1.0, 200.0, 120)
    probe = np.linspace(-6.0, 6.0, 241)[:, None]
    height = np.linspace(-8.0, 8.0, 641)[None, :]
    probe_weight = np.exp(-0.5 * probe[:, 0] ** 2)
    probe_weight /= probe_weight.sum()
    share = []
    for radius in radii:
        w = np.exp(-0.5 * height ** 2) * np.clip(radius ** 2 - (height - probe) ** 2, 0.0, None)
        w /= w.sum(axis=1, keepdims=True)
        mean = (w * height).sum(axis=1)
        share.append(float(probe_weight @ ((w * height ** 2).sum(axis=1) - mean ** 2)))
    return np.log(radii), np.asarray(share)


def ball_height_share(radius_over_sigma: np.ndarray) -> np.ndarray:
    """Share of a surface's height variance sigma^2 that the points of a ball of this radius / sigma around one of them keep.

    On a flat sheet sampled evenly with N(0, sigma^2) heights, a ball of radius R around a point at height e holds
    heights z in proportion to phi(z / sigma) (R^2 - (z - e)^2), its cross-section at z: their variance about their mean,
    averaged over e, is sigma^2 times this share (0.70 at R = 3 sigma, 0.90 at 5, 0.98 at 10, 1 on a clean sheet).
    """
    log_radii, share = _ball_height_table()
    return np.interp(np.log(np.clip(radius_over_sigma, 1.0, 200.0)), log_radii, share)


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


_SPHERE = _fibonacci_sphere(3000)
ELLIPSOID_COMPONENTS = 300
"""Gaussians on the unit sphere's Fibonacci points in the maximum-likelihood fit: about 0.4 mm apart on a rice grain,
enough where the noise is wider than that (200 to 600 gave the same fits under 1 mm noise)."""
_COMPONENTS = _fibonacci_sphere(ELLIPSOID_COMPONENTS)
FINE_COMPONENTS, FINE_NEAREST = 2400, 24
"""Where the fitted sigma is below the components' spacing the fit is redone on 2400 components, each point seeing the
24 nearest of the first fit's surface: a point between coarse components pulls the surface in (a smaller ellipsoid packs them closer), so a clean
grain read 2.2 % small on 300 (1.7 % at 150 points) and 0.9 % on 600."""
_FINE_COMPONENTS = _fibonacci_sphere(FINE_COMPONENTS)
ELLIPSOID_FTOL = 1e-6
"""L-BFGS stops when the likelihood improves by less than this relative amount (2e-9 gave the same volumes, 5x slower)."""
MAX_FIT_POINTS = 4000
"""The first fit runs on at most this many points (a clean 20 000-point grain took 8.6 s on all of them)."""


def _component_spacing(affine: np.ndarray) -> float:
    """Spacing of the coarse components on the ellipsoid x = A u + t (unit sphere's spacing times A's middle axis)."""
    return float(np.sqrt(4.0 * np.pi / len(_COMPONENTS)) * np.linalg.svd(affine, compute_uv=False)[1])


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
    """RMS relative misfit of the 2nd and 4th moments along the axes (~0 for an ellipsoid surface plus Gaussian noise)."""
    sigma_given: bool = False
    """True where `sigma` is the caller's (held fixed), False where the fit estimated it."""
    pooled_with: int = 0
    """Grains whose mean axis ratios the fit's shape prior is centred on (`fit_plant_grains`); 0: no prior."""
    chance_misfit: float = 0.0
    """The misfit that as many points drawn from the fitted ellipsoid itself reach by chance (`_chance_misfit`)."""

    @property
    def volume(self) -> float:
        return float(4.0 / 3.0 * np.pi * np.prod(self.semi_axes))

    def is_ellipsoid(self, max_misfit: float) -> bool:
        """Whether the points do not show the shape is other than an ellipsoid: misfit within `max_misfit`, or
        within what sampling alone reaches (`chance_misfit`). 150 points with 1 mm noise reach 0.25-0.5 by chance
        (the 6 moments of so few points scatter), where a cloud of thousands shows a box at 0.19. A pooled fit
        passed this on its own fit (`fit_plant_grains`); the plant's prior may move its moments off it."""
        return self.pooled_with > 0 or self.residual <= max(max_misfit, self.chance_misfit)


CHANCE_MISFIT_QUANTILE = 0.99
CHANCE_MISFIT_DRAWS = 40
"""`_chance_misfit` reads the 99th percentile of 40 samples (seeded: the same cloud reads the same)."""


def _chance_misfit(semi: np.ndarray, sigma: float, n_points: int) -> float:
    """The CHANCE_MISFIT_QUANTILE of the moment misfit of n_points drawn from the ellipsoid `semi` (area-uniform,
    plus N(0, sigma^2) noise) against that ellipsoid: what sampling alone reaches, which a fitted cloud's misfit
    (fitted to its own points, so a little lower) must exceed to show another shape."""
    rng = np.random.default_rng(0)
    w = np.sqrt(((_SPHERE / semi) ** 2).sum(axis=1))
    draws = _SPHERE[rng.choice(len(_SPHERE), size=(CHANCE_MISFIT_DRAWS, n_points), p=w / w.sum())] * semi
    draws += rng.normal(scale=sigma, size=draws.shape)
    return float(np.quantile(_moment_misfits(draws, semi, sigma), CHANCE_MISFIT_QUANTILE))


def _moment_misfits(local: np.ndarray, semi: np.ndarray, sigma: float) -> np.ndarray:
    """RMS relative misfit of the 2nd and 4th moments of each cloud local [B, n, 3] (points in the ellipsoid's frame)
    to the model's."""
    s2, s4 = _surface_moments(semi)
    sig2 = sigma * sigma
    m2, m4 = (local ** 2).mean(axis=1), (local ** 4).mean(axis=1)
    misfit = np.concatenate([(s2 + sig2) / m2 - 1.0, (s4 + 6 * sig2 * s2 + 3 * sig2 ** 2) / m4 - 1.0], axis=1)
    return np.sqrt(np.mean(misfit ** 2, axis=1))


def _negative_loglik(theta: np.ndarray, x: np.ndarray, u: np.ndarray, idx: Optional[np.ndarray] = None):
    """Negative log-likelihood (up to a constant) and its gradient in theta = (A [9], t [3], log sigma).

    idx [n, K]: the components each point sees (its nearest, enough where sigma is below their spacing); None: all.
    """
    affine, shift, log_sigma = theta[:9].reshape(3, 3), theta[9:12], theta[12]
    sig2 = np.exp(2.0 * log_sigma)
    try:
        v = np.linalg.solve(affine.T, u.T).T  # A^-T u: its length is the area element at u
    except np.linalg.LinAlgError:
        return np.inf, np.zeros_like(theta)
    v2 = (v * v).sum(axis=1)
    log_pi = 0.5 * np.log(v2)
    top_pi = log_pi.max()
    log_pi -= top_pi + np.log(np.exp(log_pi - top_pi).sum())
    y = u @ affine.T + shift
    n = len(x)
    if idx is not None:
        diff = x[:, None, :] - y[idx]  # [n, K, 3]
        d2 = (diff * diff).sum(axis=2)
        log_r = log_pi[idx] - d2 / (2.0 * sig2)
    else:
        d2 = np.maximum((x * x).sum(axis=1)[:, None] + (y * y).sum(axis=1)[None] - 2.0 * x @ y.T, 0.0)
        log_r = log_pi[None] - d2 / (2.0 * sig2)
    top = log_r.max(axis=1, keepdims=True)
    r = np.exp(log_r - top)
    total = r.sum(axis=1, keepdims=True)
    loglik = float((top + np.log(total)).sum()) - 3.0 * n * log_sigma
    r /= total
    if idx is not None:
        flat = idx.ravel()
        ru = np.bincount(flat, weights=r.ravel(), minlength=len(u))
        residual = np.stack([np.bincount(flat, weights=(r * diff[..., c]).ravel(), minlength=len(u))
                             for c in range(3)], axis=1)
    else:
        ru = r.sum(axis=0)
        residual = r.T @ x - y * ru[:, None]
    # residual [M, 3]: sum_i r_ij (x_i - y_j)
    grad_a = residual.T @ u / sig2
    # the weights pi_j = w_j / sum w depend on A: d log w_j / dA = -v_j (A^-1 v_j)^T / |v_j|^2
    excess = ru - n * np.exp(log_pi)
    grad_a -= (v * (excess / v2)[:, None]).T @ np.linalg.solve(affine, v.T).T
    grad_t = residual.sum(axis=0) / sig2
    grad_s = float((r * d2).sum()) / sig2 - 3.0 * n
    return -loglik, -np.concatenate([grad_a.ravel(), grad_t, [grad_s]])


@dataclass(frozen=True)
class ShapePrior:
    """A Gaussian prior on an ellipsoid's log axis ratios (log(b / a), log(c / a)), a >= b >= c its semi-axes."""

    log_ratios: np.ndarray
    """[2] the prior's mean."""
    sd: float
    """Its standard deviation on each ratio's log."""


def _log_ratios(affine: np.ndarray) -> np.ndarray:
    s = np.linalg.svd(affine, compute_uv=False)
    return np.log(s[1:]) - np.log(s[0])


def _prior_penalty(theta: np.ndarray, prior: ShapePrior) -> Tuple[float, np.ndarray]:
    """Negative log prior (up to a constant) of theta's axis ratios, and its gradient in theta.

    The semi-axes are A's singular values, d s_i / dA = u_i v_i^T, so the gradient needs no more than A's SVD."""
    u, s, vt = np.linalg.svd(theta[:9].reshape(3, 3))
    z = (np.log(s[1:]) - np.log(s[0]) - prior.log_ratios) / prior.sd
    d_log_s = np.array([-z.sum(), z[0], z[1]]) / prior.sd
    grad = np.zeros_like(theta)
    grad[:9] = np.einsum("i,ji,ik->jk", d_log_s / s, u, vt).ravel()
    return 0.5 * float(z @ z), grad


def _maximise(theta: np.ndarray, x: np.ndarray, u: np.ndarray, idx: Optional[np.ndarray],
              fix_sigma: bool, prior: Optional[ShapePrior] = None) -> np.ndarray:
    """theta that maximises the likelihood (times `prior`, if given) from `theta`; with fix_sigma its log sigma
    (theta[12]) stays as given."""
    options = {"maxiter": 500, "ftol": ELLIPSOID_FTOL}

    def objective(full: np.ndarray):
        value, grad = _negative_loglik(full, x, u, idx)
        if prior is not None and np.isfinite(value):
            penalty, penalty_grad = _prior_penalty(full, prior)
            value, grad = value + penalty, grad + penalty_grad
        return value, grad

    if not fix_sigma:
        return minimize(objective, theta, jac=True, method="L-BFGS-B", options=options).x

    def shape_only(free: np.ndarray):
        value, grad = objective(np.concatenate([free, theta[12:]]))
        return value, grad[:12]

    return np.concatenate([minimize(shape_only, theta[:12], jac=True, method="L-BFGS-B", options=options).x,
                           theta[12:]])


def _normalise(pts: np.ndarray):
    """(x, centre, scale, start): the points centred and divided by their largest standard deviation (the optimiser's
    tolerances then do not depend on the dataset's units), and the moments' ellipsoid as a starting affine map."""
    if len(pts) < 20:
        raise TraitError(f"too few points for an ellipsoid fit ({len(pts)})")
    centre = pts.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((pts - centre).T))
    if evals[0] <= 0 or evals[0] / evals[-1] < 1e-8:
        raise TraitError("degenerate shape (flat or collinear points), no ellipsoid")
    scale = float(np.sqrt(evals[-1]))
    start = evecs @ np.diag(np.sqrt(3.0 * evals / evals[-1])) @ evecs.T
    return (pts - centre) / scale, centre, scale, start


def fit_ellipsoid_noisy(points: np.ndarray, sigma: Optional[float] = None) -> EllipsoidFit:
    """Maximum-likelihood ellipsoid and noise level of a surface cloud blurred by isotropic Gaussian noise.

    Model: points = area-uniform samples of the ellipsoid x = A u + t (u on the unit sphere) + N(0, sigma^2 I).
    The surface is a mixture of Gaussians on the images of fixed sphere points u_j, each weighted by the map's
    area element |A^-T u_j|, and (A, t, sigma) maximise the likelihood of the points (L-BFGS on the exact
    gradient; an EM like coherent point drift's affine step converged to the same fit but took ~250 iterations at
    1 mm noise). It uses the whole distribution of the points, not two moments: on generated 7 x 3 x 2 mm grains
    with 1 mm noise and 20 % dropped on one side (~150 points) the median |volume error| fell from 42 % (method
    of moments, whose thin axis collapsed to zero on a quarter of them) to 24 %, and on clean ones from 3.2 %
    to 0.2 %. The Cramer-Rao bound there is a 42 % standard deviation of log volume with sigma unknown (22 %
    with sigma known): one instance holds no more. `residual` is the RMS relative misfit of the six moments
    along the fitted axes.

    sigma: the noise if known (the plant's: its grains' joint one or its leaves', `table.plant_noise`); it is then
    held fixed, unless it is below the coarse components' spacing (a clean cloud: the mixture would be spiky between
    them).
    On the bench's kind of noisy grains sigma given exactly took the median |volume error| from 27 % to 18-20 %, but
    the volume follows sigma steeply (d ln V / d ln sigma -3 to -5 at sigma = the thin semi-axis): sigma 5 % high read
    them 31 % small (signed median), 10 % low 19 % large, so a given sigma must be good to a per cent or two.
    """
    pts = np.asarray(points, dtype=np.float64)
    return _ellipsoid(pts, *_own_fit(pts, sigma))


def _own_fit(pts: np.ndarray, sigma: Optional[float]) -> Tuple[np.ndarray, float, np.ndarray, bool]:
    """(centre, scale, theta, sigma held fixed) of `fit_ellipsoid_noisy`, theta in the normalised frame."""
    x, centre, scale, start = _normalise(pts)
    # a known sigma below the coarse components' spacing (a clean grain, measured on the moments' ellipsoid,
    # which the noise only widens) would make the mixture spiky between them: sigma is then fitted
    fixed = sigma is not None and sigma / scale >= _component_spacing(start)
    theta = _start_theta(start, np.log(sigma / scale) if fixed else np.log(0.2))
    return centre, scale, _fit_theta(x, theta, fixed), fixed


def _fit_theta(x: np.ndarray, theta: np.ndarray, fixed: bool, prior: Optional[ShapePrior] = None) -> np.ndarray:
    """The fit from `theta` on the normalised points `x`: on a subset, then on all of them, on finer components
    where sigma is below the coarse ones' spacing."""
    sub = _fit_subset(x)
    theta = _maximise(theta, sub, _COMPONENTS, None, fixed, prior)
    if np.exp(theta[12]) < _component_spacing(theta[:9].reshape(3, 3)):  # sigma below the components' spacing: they are too coarse for the surface
        fine = _FINE_COMPONENTS @ theta[:9].reshape(3, 3).T + theta[9:12]
        idx = cKDTree(fine).query(x, k=FINE_NEAREST)[1]  # kept through the refit: the surface moves by ~1 %
        theta = _maximise(theta, x, _FINE_COMPONENTS, idx, fixed, prior)
    elif len(sub) < len(x):
        theta = _maximise(theta, x, _COMPONENTS, None, fixed, prior)
    return theta


def _start_theta(start: np.ndarray, log_sigma: float) -> np.ndarray:
    """theta = (A [9], t [3], log sigma) of the moments' ellipsoid `start`, in the normalised frame."""
    return np.concatenate([start.ravel(), np.zeros(3), [log_sigma]])


def _fit_subset(x: np.ndarray) -> np.ndarray:
    """At most MAX_FIT_POINTS of the normalised points (the same ones every call): the likelihood costs points x
    components per step."""
    if len(x) <= MAX_FIT_POINTS:
        return x
    return x[np.random.default_rng(0).choice(len(x), MAX_FIT_POINTS, replace=False)]


def _ellipsoid(pts: np.ndarray, centre: np.ndarray, scale: float, theta: np.ndarray, fixed: bool,
               pooled_with: int = 0) -> EllipsoidFit:
    """The fit of theta (normalised frame) back in the points' units, with its moment misfit."""
    affine, shift, sigma = theta[:9].reshape(3, 3), theta[9:12], float(np.exp(theta[12]))
    rot, semi, _ = np.linalg.svd(affine)
    semi, sigma = semi * scale, sigma * scale
    centre = centre + shift * scale
    axes = rot.T  # rows, largest semi-axis first
    local = (pts - centre) @ axes.T
    return EllipsoidFit(semi_axes=semi, sigma=sigma, centre=centre, axes=axes,
                        residual=float(_moment_misfits(local[None], semi, sigma)[0]), sigma_given=fixed,
                        pooled_with=pooled_with, chance_misfit=_chance_misfit(semi, sigma, len(pts)))


SHARED_NOISE_MIN_GRAINS = 5
"""Grains needed for a joint noise estimate; with fewer, one grain's sigma is worth little more than its own fit's."""
SHARED_NOISE_MAX_GRAINS = 40
"""At most this many grains (the first to qualify, in a fixed random order) enter the joint estimate (its standard error
~1.6 % at 40 grains of ~150 points)."""
SHARED_NOISE_LOG_TOL = 0.003
"""The search over log sigma stops at this width (0.3 % in sigma, ~1 % in a grain's volume)."""
SHARED_NOISE_CURVATURE_STEP = 0.05
"""The profile's curvature, whose inverse root is the standard error of log sigma, is read over +-5 % in sigma."""


@dataclass(frozen=True)
class SharedNoise:
    sigma: float
    """Noise standard deviation per coordinate (dataset units)."""
    log_se: float
    """Standard error of log sigma from the profile likelihood's curvature (inf where it is not convex there)."""
    n_grains: int


def fit_shared_noise(clouds: Sequence[np.ndarray], max_misfit: float) -> Optional[SharedNoise]:
    """The noise sigma of several grains of one reconstruction, each with its own ellipsoid, and its standard error.

    sigma maximises the grains' summed profile likelihood: every sigma tried refits each grain's ellipsoid with that
    sigma held fixed, from the moments' start (a fit warm-started from the last sigma's stopped early, on L-BFGS's
    relative tolerance, and made the profile ragged), and a bounded 1-D search over log sigma takes the best. One
    grain of ~150 points cannot tell noise from thickness (its own sigma scatters so that its volume reads a median
    33 % off); several grains share one sigma, to a standard error of about 3.5 % at 8 grains and 1.8 % at 30
    (generated rice grains, 1 mm noise).
    Grains enter only where their own first fit is an ellipsoid (`EllipsoidFit.is_ellipsoid`) wider in noise than
    the fit's components are apart (a clean cloud's sigma is fitted per grain anyway). None where fewer than
    SHARED_NOISE_MIN_GRAINS grains qualify, or none of the first SHARED_NOISE_MIN_GRAINS fitted does (a clean cloud:
    its grains' first fits cost 40 ms each, as their sigma runs to zero).
    """
    usable = []
    fitted = 0
    # grains in an order spread over the plant, until SHARED_NOISE_MAX_GRAINS qualify: a panicle of 150 grains does
    # not pay 150 first fits for the 40 it uses
    for k in np.random.default_rng(0).permutation(len(clouds)):
        if fitted == SHARED_NOISE_MIN_GRAINS and not usable:
            return None  # a clean reconstruction: no grain is wider in noise than the components are apart
        if len(usable) == SHARED_NOISE_MAX_GRAINS:
            break
        pts = np.asarray(clouds[k], dtype=np.float64)
        try:
            x, centre, scale, start = _normalise(pts)
        except TraitError:
            continue
        fitted += 1
        sub = _fit_subset(x)
        theta = _maximise(_start_theta(start, np.log(0.2)), sub, _COMPONENTS, None, fix_sigma=False)
        if (np.exp(theta[12]) >= _component_spacing(theta[:9].reshape(3, 3))
                and _ellipsoid(pts, centre, scale, theta, False).is_ellipsoid(max_misfit)):
            usable.append((sub, scale, start, theta[12] + np.log(scale)))
    if len(usable) < SHARED_NOISE_MIN_GRAINS:
        return None

    def total(log_sigma: float) -> float:
        return sum(_negative_loglik(_maximise(_start_theta(start, log_sigma - np.log(scale)), x, _COMPONENTS, None,
                                              fix_sigma=True), x, _COMPONENTS)[0]
                   for x, scale, start, _ in usable)

    guess = float(np.median([own for *_, own in usable]))
    best = minimize_scalar(total, bounds=(guess - 0.5, guess + 0.5), method="bounded",
                           options={"xatol": SHARED_NOISE_LOG_TOL})
    step = SHARED_NOISE_CURVATURE_STEP
    curvature = (total(best.x + step) + total(best.x - step) - 2.0 * best.fun) / step ** 2
    log_se = float(1.0 / np.sqrt(curvature)) if curvature > 0 else float("inf")
    return SharedNoise(float(np.exp(best.x)), log_se, len(usable))


SHAPE_PRIOR_SD = 0.2
"""Standard deviation of the plant's shape prior on a grain's log axis ratios: a weak prior. Grains of one plant are
alike (rice grains' length, width and thickness vary by ~5 % within a cultivar), so 0.2 lets a grain's own points
move it far from its plant's shape wherever they can tell; on `bench_traits.py`'s kind of noisy grains (16 plants of
8, 1 mm jitter, 20 % dropped on one side, sigma held at the truth) 0.1, 0.2 and 0.3 read the volumes alike (median
|error| 13.9 / 14.0 / 13.5 % after four rounds, against 18.3 % for each grain alone)."""
SHAPE_POOL_MIN_GRAINS = 5
"""Grains needed for a plant's shape prior, as for a joint noise (`SHARED_NOISE_MIN_GRAINS`)."""
SHAPE_POOL_TOL = 0.01
"""The prior's mean is refitted until it moves less than this in log ratio (~1 %); two or three rounds."""
SHAPE_POOL_MAX_ROUNDS = 5


def fit_plant_grains(clouds: Sequence[np.ndarray], sigma: Optional[float], max_misfit: float,
                     map_fn: Callable = map) -> List[Optional[EllipsoidFit]]:
    """Each grain's ellipsoid (`fit_ellipsoid_noisy` with `sigma`), its axis ratios drawn towards its plant's.

    With 1 mm of noise on a grain 2 mm thick the likelihood cannot tell the grain's thickness from the noise (the
    Cramer-Rao bound is a 22 % standard deviation of log volume with sigma known), and its maximum is skewed: one in
    seven such grains collapses its thin axis and reads 40 % small or worse (19 of 128 at sigma exact; 5 of them when
    fitted together). The grains of one plant share a
    shape, so their axis ratios get a Gaussian prior (SHAPE_PRIOR_SD in log) centred on their mean, which is
    estimated with them: the maximum of the grains' summed posterior, by turns (each grain's fit under the prior,
    then the mean of their ratios; it starts from the median of their own fits). Each grain keeps its own size and
    orientation. On `bench_traits.py`'s kind of noisy grains (16 plants of 8) it took the median |volume error| from
    18.3 to 14.1 % with sigma held at the truth, and 22.8 to 17.8 % with it 2 % high (the mean log error -0.26 to
    -0.12 and -0.39 to -0.21: the collapsed grains come back); what remains is the bias the plant's grains share.
    Only grains whose sigma is held at `sigma` and whose own fit is an ellipsoid (`EllipsoidFit.is_ellipsoid`)
    enter, and only where SHAPE_POOL_MIN_GRAINS do; the others keep their own fit. None where a cloud has no fit
    (too few points, flat). map_fn: the `map` the grains' independent fits go through (a thread pool's: the fits do
    not depend on it).
    """
    def own(pts: np.ndarray) -> Optional[Tuple[np.ndarray, float, np.ndarray, bool]]:
        try:
            return _own_fit(pts, sigma)
        except TraitError:
            return None

    clouds = [np.asarray(cloud, dtype=np.float64) for cloud in clouds]
    fits: List[Optional[EllipsoidFit]] = []
    pooled = []  # [index, points, normalised points, centre, scale, theta]
    for k, (pts, fit) in enumerate(zip(clouds, map_fn(own, clouds))):
        if fit is None:
            fits.append(None)
            continue
        centre, scale, theta, fixed = fit
        fits.append(_ellipsoid(pts, centre, scale, theta, fixed))
        if fixed and fits[-1].is_ellipsoid(max_misfit):
            pooled.append([k, pts, (pts - centre) / scale, centre, scale, theta])
    if len(pooled) < SHAPE_POOL_MIN_GRAINS:
        return fits
    mean = np.median([_log_ratios(g[5][:9].reshape(3, 3)) for g in pooled], axis=0)
    for _ in range(SHAPE_POOL_MAX_ROUNDS):
        prior = ShapePrior(mean, SHAPE_PRIOR_SD)
        thetas = list(map_fn(_fit_theta, [g[2] for g in pooled], [g[5] for g in pooled], repeat(True), repeat(prior)))
        for g, theta in zip(pooled, thetas):
            g[5] = theta
        previous, mean = mean, np.mean([_log_ratios(g[5][:9].reshape(3, 3)) for g in pooled], axis=0)
        if np.abs(mean - previous).max() < SHAPE_POOL_TOL:
            break
    for k, pts, _, centre, scale, theta in pooled:
        fits[k] = _ellipsoid(pts, centre, scale, theta, True, pooled_with=len(pooled))
    return fits
