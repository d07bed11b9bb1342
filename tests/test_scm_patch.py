"""Patch approximation for Bekker b: row-span polygon of a body's hit nodes vs Chrono's exact
4-connected components + convex hull of node centres (NumPy reference)."""

import jax.numpy as jnp  # noqa: E402
import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.soil.raycast import ray_capsule  # noqa: E402
from cobrax.soil.scm import row_span_patch, span_patch  # noqa: E402


def hull(points):
    """Monotone-chain convex hull; returns (area, perimeter) like ChConvexHull2D."""
    pts = sorted(set(map(tuple, points)))
    if len(pts) < 3:
        return 0.0, (2 * np.hypot(*np.subtract(pts[0], pts[-1])) if len(pts) == 2 else 0.0)
    cross = lambda o, a, b: (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    lo, up = [], []
    for p in pts:
        while len(lo) >= 2 and cross(lo[-2], lo[-1], p) <= 0:
            lo.pop()
        lo.append(p)
    for p in reversed(pts):
        while len(up) >= 2 and cross(up[-2], up[-1], p) <= 0:
            up.pop()
        up.append(p)
    h = np.array(lo[:-1] + up[:-1])
    x, y = h[:, 0], h[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    return area, np.sum(np.hypot(*(h - np.roll(h, -1, axis=0)).T))


def components(mask):
    lab = -np.ones(mask.shape, int)
    n = 0
    for start in zip(*np.nonzero(mask)):
        if lab[start] >= 0:
            continue
        stack, lab[start] = [start], n
        while stack:
            r, c = stack.pop()
            for q in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
                if 0 <= q[0] < mask.shape[0] and 0 <= q[1] < mask.shape[1] and mask[q] and \
                        lab[q] < 0:  # fmt: skip
                    lab[q] = n
                    stack.append(q)
        n += 1
    return lab, n


def exact_b(mask, d):
    lab, n = components(mask)
    big = np.argmax(np.bincount(lab[lab >= 0]))
    r, c = np.nonzero(lab == big)
    A, L = hull(np.stack([c * d, r * d], axis=1))
    return 2 * A / L


def footprint(yaw, sink, d=0.02, W=24, off=(0.3, 0.7)):
    """Hit mask of a horizontal capsule (r 4 cm, inner 0.1417 m, COBRA link) sunk by ``sink``."""
    a = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    c = np.array([(W / 2 - 0.5 + off[0]) * d, (W / 2 - 0.5 + off[1]) * d, 0.04 - sink])
    X, Y = np.meshgrid(np.arange(W) * d, np.arange(W) * d)
    z = ray_capsule(jnp.stack([X, Y], -1), jnp.asarray(c), jnp.asarray(a), 0.04, 0.07085)
    return np.asarray(z) <= 0.1  # within Chrono's test height above the flat surface


def test_plate_is_exact():
    m = np.zeros((16, 16), bool)
    m[3:13, 4:14] = True
    p = row_span_patch(jnp.asarray(m), 0.02)
    assert float(p.area) == pytest.approx(0.18**2, rel=1e-6)
    assert float(p.perimeter) == pytest.approx(0.72, rel=1e-6)
    assert 2 * float(p.area) / float(p.perimeter) == pytest.approx(exact_b(m, 0.02), rel=1e-6)


def test_capsule_footprint_error_is_small():
    errs = []
    for yaw in np.deg2rad([0, 10, 22.5, 30, 45, 60, 80, 100, 135, 150]):
        for off in ((0.3, 0.7), (0.0, 0.0), (0.5, 0.2)):
            m = footprint(yaw, 0.01, off=off)
            p = span_patch(jnp.asarray(m), 0.02)
            b = 2 * float(p.area) / float(p.perimeter)
            errs.append(b / exact_b(m, 0.02) - 1)
    errs = np.abs(errs)
    print(f"span-polygon b error vs exact hull: max {errs.max():.4f}, mean {errs.mean():.4f}")
    # Measured: max 6.1 %, mean 1.7 % (the span polygon lies inside the hull: b slightly small).
    assert errs.max() < 0.07 and errs.mean() < 0.03
    assert errs.max() > 0  # the approximation is not trivially exact for rotated footprints
