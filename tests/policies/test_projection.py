"""Constraints.project: the vectorised projection equals the per-block one."""

import numpy as np

from isreplay.policies.base import Constraints


def project_floored_simplex(v, floor):
    """Reference: bisection on the shift τ of max(v - τ, floor) so that Σ = 1."""
    lo, hi = v.min() - 1.0, v.max()
    for _ in range(200):
        tau = 0.5 * (lo + hi)
        if np.maximum(v - tau, floor).sum() > 1.0:
            lo = tau
        else:
            hi = tau
    return np.maximum(v - 0.5 * (lo + hi), floor)


def test_vectorised_projection_equals_per_block_projection():
    rng = np.random.default_rng(0)
    parts = [Constraints.simplex(5, 2, 1e-3), Constraints.simplex(3, 4, 1e-3), Constraints.simplex(2, 2, 1e-3)]
    c = Constraints.concat(parts)
    for scale in (0.01, 1.0, 10.0):
        theta = rng.normal(0.3, scale, c.dim)
        got = c.project(theta)
        want = np.concatenate([project_floored_simplex(theta[s:e], c.floor) for s, e in c.blocks])
        np.testing.assert_allclose(got, want, atol=1e-12)
        assert c.contains(got)
    box = Constraints.box(np.full(3, -1.0), np.full(3, 2.0))
    np.testing.assert_allclose(box.project(np.array([-5.0, 0.5, 9.0])), [-1.0, 0.5, 2.0])


def test_projecting_many_rows_gives_each_row_exactly_its_own_projection():
    """Constraints.project_many (the bounded search's edge bisection projects all its
    segments at once) equals project row by row, to the last bit, box coordinates too."""
    rng = np.random.default_rng(1)
    c = Constraints.concat([Constraints.simplex(5, 3, 1e-3), Constraints.simplex(2, 4, 1e-3),
                            Constraints.box(np.full(2, -1.0), np.full(2, 2.0))])
    thetas = rng.normal(0.3, 2.0, (9, c.dim))
    got = c.project_many(thetas)
    for row, theta in zip(got, thetas):
        np.testing.assert_array_equal(row, c.project(theta))
    assert got.shape == thetas.shape
