"""Yao's discontinuous projection (adaptation laws Eqs. 14 and 23)."""

import numpy as np

from exo_mj.control.projection import proj, projected_update


def _yao_reference(theta, rate, lo, hi):
    """The definition, written literally, one element at a time."""
    out = []
    for t, r, a, b in zip(theta, rate, lo, hi):
        if (t == b and r > 0) or (t == a and r < 0):
            out.append(0.0)
        else:
            out.append(r)
    return np.array(out)


def _random_bounds(rng, n):
    lo = rng.uniform(-10.0, 5.0, n)
    return lo, lo + rng.uniform(0.1, 10.0, n)


def test_projection_keeps_estimates_within_bounds():
    # Exact: the invariant lo ≤ θ̂ ≤ hi must hold at every sample, no tolerance. Rates are
    # large (≈ 30 bound widths per second at ts = 0.01) so the bounds are hit often; the test
    # also asserts that they were hit, or it would prove nothing.
    rng = np.random.default_rng(20240601)
    n = 6
    lo, hi = _random_bounds(rng, n)
    theta = rng.uniform(lo, hi)
    hits = 0
    for _ in range(5000):
        rate = rng.normal(0.0, 30.0, n) * (hi - lo)
        theta = np.array([projected_update(*x, 0.01) for x in zip(theta, rate, lo, hi)])
        assert np.all(lo <= theta) and np.all(theta <= hi)
        hits += int(np.sum((theta == lo) | (theta == hi)))
    assert hits > 1000


def test_projection_equals_yao_definition_elementwise():
    # Exact equality: the projection is a selection, not an arithmetic approximation. Estimates
    # are drawn on the lower bound, on the upper bound or inside, rates positive, negative or 0,
    # so every branch of the definition is exercised.
    rng = np.random.default_rng(7)
    n = 400
    lo, hi = _random_bounds(rng, n)
    where = rng.integers(0, 3, n)
    theta = np.select([where == 0, where == 1], [lo, hi], rng.uniform(lo, hi))
    rate = rng.normal(0.0, 1.0, n) * rng.integers(0, 2, n)
    got = proj(theta, rate, lo, hi)
    assert np.array_equal(got, _yao_reference(theta, rate, lo, hi))
    assert np.any(got == 0.0) and np.any((got == 0.0) & (rate != 0.0))


def test_projection_property_used_by_the_arc_proof():
    # Yao's property P2: θ̃ᵀ(Proj(Γτ) − Γτ) ≤ 0 for every true θ inside the bounds, which makes
    # the adaptation term drop out of the Lyapunov derivative. Exact sign test (products of
    # finite floats, one factor is 0 or the signs are opposite).
    rng = np.random.default_rng(11)
    n = 400
    lo, hi = _random_bounds(rng, n)
    theta_true = rng.uniform(lo, hi)
    where = rng.integers(0, 3, n)
    theta_hat = np.select([where == 0, where == 1], [lo, hi], rng.uniform(lo, hi))
    rate = rng.normal(0.0, 1.0, n)
    assert np.all((theta_hat - theta_true) * (proj(theta_hat, rate, lo, hi) - rate) <= 0.0)
