"""Robust, weighted averages of rotations and of object centres seen from many views.

Pure numpy.  Robustness is iteratively re-weighted least squares with a Cauchy weight
``1 / (1 + (r/c)²)`` whose width ``c`` follows the residuals (a multiple of their median,
never below a floor), so a few wild views (a flipped box, a bad mask) lose their say
while the rest keep theirs.
"""
from __future__ import annotations

import numpy as np

from lapose.geometry.rotation import align_about_y, geodesic_angle_deg, project_to_rotation

#: IRLS rounds; the estimates settle in well under ten on every case we measured.
ROUNDS = 10


def cauchy_weights(residuals: np.ndarray, width: float) -> np.ndarray:
    """Cauchy IRLS weights ``1 / (1 + (r/width)²)``."""
    return 1.0 / (1.0 + (np.asarray(residuals, dtype=np.float64) / width) ** 2)


def robust_width(residuals: np.ndarray, floor: float, factor: float = 2.5) -> float:
    """Cauchy width from the residuals: ``factor`` × their median, at least ``floor``."""
    return max(float(factor * np.median(residuals)), floor) if len(residuals) else floor


def robust_rotation_mean(R: np.ndarray, weights: np.ndarray | None = None,
                         floor_deg: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Robust weighted chordal mean of (N, 3, 3) rotations → (mean 3×3, residual angles (N,) in degrees)."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    w0 = np.ones(len(R)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    mean = project_to_rotation(np.tensordot(w0, R, axes=1))
    for _ in range(ROUNDS):
        residual = geodesic_angle_deg(R, mean)
        w = w0 * cauchy_weights(residual, robust_width(residual, floor_deg))
        new = project_to_rotation(np.tensordot(w, R, axes=1))
        if geodesic_angle_deg(new, mean) < 1e-4:
            mean = new
            break
        mean = new
    return mean, geodesic_angle_deg(R, mean)


def robust_axis_mean(vectors: np.ndarray, weights: np.ndarray | None = None,
                     floor_deg: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Robust weighted mean direction of (N, 3) vectors → (unit 3-vector, residual angles (N,) in degrees)."""
    v = np.asarray(vectors, dtype=np.float64).reshape(-1, 3)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    w0 = np.ones(len(v)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)

    def angles(axis):
        return np.degrees(np.arccos(np.clip(v @ axis, -1.0, 1.0)))

    mean = w0 @ v
    mean /= np.linalg.norm(mean)
    for _ in range(ROUNDS):
        residual = angles(mean)
        w = w0 * cauchy_weights(residual, robust_width(residual, floor_deg))
        new = w @ v
        new /= np.linalg.norm(new)
        if float(new @ mean) > 1.0 - 1e-12:
            mean = new
            break
        mean = new
    return mean, angles(mean)


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b`` (3×3)."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Opposite vectors: half a turn about any axis perpendicular to a.
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        perp /= np.linalg.norm(perp)
        return 2.0 * np.outer(perp, perp) - np.eye(3)
    k = axis / s
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * cross + (1.0 - c) * (cross @ cross)


def symmetric_rotation_mean(R: np.ndarray, weights: np.ndarray | None = None,
                            floor_deg: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Mean of rotations of a y-symmetric object (bottle, bowl, can) → (3×3, y-axis residuals (N,) in degrees).

    Only the y axis is observable, so it is averaged on its own (robust mean direction);
    each view's spin about y never tilts it.  The returned rotation carries that y axis and,
    as its spin, the views' spins brought onto it (each view tilted minimally onto the mean
    axis, then turned about y onto the first view's and chordally averaged) — one fixed,
    arbitrary but consistent choice.
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    axis, residual = robust_axis_mean(R[:, :, 1], weights, floor_deg)
    upright = np.stack([minimal_rotation(r[:, 1], axis) @ r for r in R])
    reference = upright[int(np.argmin(residual))]
    spun = np.stack([align_about_y(r, reference) for r in upright])
    w = (np.ones(len(R)) if weights is None else np.asarray(weights, dtype=np.float64)) * \
        cauchy_weights(residual, robust_width(residual, floor_deg))
    mean = project_to_rotation(np.tensordot(w, spun, axes=1))
    mean = minimal_rotation(mean[:, 1], axis) @ mean   # exactly the averaged axis
    return mean, residual


def fit_centre(origins: np.ndarray, offsets: np.ndarray, weights: np.ndarray | None = None,
               depth_weight: float = 0.05, floor: float = 0.02) -> tuple[np.ndarray, float, np.ndarray]:
    """One object centre X and scale D from many views: ``X ≈ Cᵢ + D·vᵢ``.

    ``origins`` (N, 3): camera centres Cᵢ; ``offsets`` (N, 3): each view's scale-free centre
    offset vᵢ = R_world_camᵢ·t_normᵢ (the camera → object vector divided by the object's
    scale).  Both unknowns enter linearly, so this is a weighted linear least squares: a
    triangulation of the rays vᵢ when the camera moves, and still well posed when it does not
    (the depths t_norm_z then carry it).  Errors along each ray (depth) are down-weighted by
    ``depth_weight`` against errors across it, because a 2D centre is far more precise than a
    scale-free depth.  Robust (Cauchy IRLS on ‖rᵢ‖/D, width ≥ ``floor``).

    Returns ``(X (3,), D, residuals (N,))``: each view's disagreement rᵢ = Cᵢ + D·vᵢ − X in
    t_norm units (fractions of the object's size), in the same metric as the fit:
    ``sqrt(‖rᵢ across the ray‖² + depth_weight·‖rᵢ along it‖²) / D``.
    """
    C = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)
    n = len(C)
    w0 = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    # Per-view metric on the residual: across-ray error counts fully, along-ray by depth_weight.
    W = np.eye(3)[None] - (1.0 - depth_weight) * u[:, :, None] * u[:, None, :]

    def solve(w):
        # Unknowns z = (X, D); residual rᵢ = Cᵢ + D·vᵢ − X = Aᵢ z + Cᵢ with Aᵢ = [−I | vᵢ].
        A = np.concatenate([-np.broadcast_to(np.eye(3), (n, 3, 3)), v[:, :, None]], axis=2)
        lhs = np.einsum("n,nji,njk,nkl->il", w, A, W, A)
        rhs = -np.einsum("n,nji,njk,nk->i", w, A, W, C)
        z = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        return z[:3], float(z[3])

    def residuals(X, D):
        r = C + D * v - X
        return np.sqrt(np.einsum("ni,nij,nj->n", r, W, r)) / max(abs(D), 1e-12)

    X, D = solve(w0)
    for _ in range(ROUNDS):
        r = residuals(X, D)
        X_new, D_new = solve(w0 * cauchy_weights(r, robust_width(r, floor)))
        done = np.linalg.norm(X_new - X) <= 1e-9 * max(abs(D), 1e-12) and abs(D_new - D) <= 1e-9 * abs(D)
        X, D = X_new, D_new
        if done:
            break
    return X, D, residuals(X, D)


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """Weighted median of (N,) values (the smallest value holding half the total weight)."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    weights = np.asarray(weights, dtype=np.float64).reshape(-1)
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])
