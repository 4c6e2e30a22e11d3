"""Discontinuous parameter projection of adaptive robust control (Yao & Tomizuka 1997).

Used by the adaptation laws Eq. 14 (β̂ of the force loop) and Eq. 23 (θ̂e of the motion loop).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def proj(theta_hat: ArrayLike, rate: ArrayLike, lo: ArrayLike, hi: ArrayLike) -> np.ndarray:
    """Yao's projection, element by element (continuous-time definition)::

        Proj_θ̂(•)_i = 0    if θ̂_i = θ_i,max and •_i > 0,
                         or θ̂_i = θ_i,min and •_i < 0,
                      •_i  otherwise.

    ``rate`` is the unprojected update Γτ; ``lo``/``hi`` are θ_min/θ_max. An estimate beyond a
    bound (which :func:`projected_update` never produces) is treated as on it.
    """
    theta_hat, rate, lo, hi = np.broadcast_arrays(
        *(np.asarray(a, dtype=float) for a in (theta_hat, rate, lo, hi))
    )
    blocked = ((theta_hat >= hi) & (rate > 0.0)) | ((theta_hat <= lo) & (rate < 0.0))
    return np.where(blocked, 0.0, rate)


def projected_update(
    theta_hat: ArrayLike, rate: ArrayLike, lo: ArrayLike, hi: ArrayLike, ts_s: float
) -> np.ndarray:
    """One sample of θ̂' = Proj_θ̂(Γτ): θ̂⁺ = clip(θ̂ + ts·Proj_θ̂(Γτ), θ_min, θ_max).

    The Euler step alone can overshoot a bound from the inside; the clip is the boundary
    condition of the discrete-time projection (the estimate stops *on* the bound), which is
    what keeps θ̂ ∈ [θ_min, θ_max] for every sample, the property the ARC proof relies on
    (|θ̃_i| ≤ θ_i,max − θ_i,min).
    """
    return np.clip(np.asarray(theta_hat, dtype=float) + ts_s * proj(theta_hat, rate, lo, hi), lo, hi)
