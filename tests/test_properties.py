"""Property tests on random trilinear cells (hypothesis)."""

import _oracles as O
import jax
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import isojax

corner_values = st.lists(
    st.floats(-10, 10, allow_nan=False, width=32), min_size=8, max_size=8
).filter(lambda c: min(c) < -1e-3 and max(c) > 1e-3)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    corners=corner_values, spacing=st.tuples(*[st.floats(0.1, 5.0)] * 3), seed=st.integers(0, 2**31)
)
def test_points_lie_on_the_surface_in_the_cell(corners, spacing, seed):
    vals = np.zeros((2, 2, 2), np.float32)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                vals[dx, dy, dz] = corners[dx + 2 * dy + 4 * dz]
    h = np.asarray(spacing)
    surf = isojax.isosurface(isojax.Volume(vals, spacing=h), 0.0)
    # inside="below": the normal is then the gradient's direction
    pts, nrm, info = isojax.sample_with_normals(jax.random.key(seed), surf, 300, inside="below")
    local = pts / h
    assert np.all((local >= -1e-6) & (local <= 1 + 1e-6))
    scale = np.abs(vals).max()
    assert np.abs(O.trilinear(corners, *local.T)).max() < 2e-5 * scale
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-4)
    # the normal is the world gradient's direction (anisotropic spacing included)
    e = 1e-3
    grad = np.stack(
        [
            (
                O.trilinear(corners, *(local + e * np.eye(3)[d]).T)
                - O.trilinear(corners, *(local - e * np.eye(3)[d]).T)
            )
            / (2 * e * h[d])
            for d in range(3)
        ],
        axis=1,
    )
    gn = np.linalg.norm(grad, axis=1)
    ok = gn > 1e-2 * scale / h.max()
    cos = np.sum(grad[ok] * nrm[ok], axis=1) / gn[ok]
    assert np.all(cos > 0.999)
    assert info.accepted == 300 and info.proposals >= 300
