"""The danger map's product-form combination against its definition and the former difference form."""

from __future__ import annotations

import numpy as np
from test_danger import _brute_force  # P(>= 2 occupied) by enumerating every occupancy pattern

from service.danger_map import _atlas, _Windows, combine_danger


def _difference_form(p: np.ndarray) -> np.ndarray:
    """The former evaluation: 1 - P0 - P1 in the log domain, certain occupants counted apart."""
    ones = p >= 1.0 - 1e-12
    c1 = ones.sum(axis=0)
    q = np.where(ones, 0.0, p)
    log0 = np.log1p(-q).sum(axis=0)
    ratio = (q / (1.0 - q)).sum(axis=0)
    d = -np.expm1(log0) - np.exp(log0) * ratio
    d = np.where(c1 == 1, -np.expm1(log0), d)
    d = np.where(c1 >= 2, 1.0, d)
    return np.clip(d, 0.0, 1.0)


def test_product_form_is_the_definition_and_the_former_form_to_rounding():
    rng = np.random.default_rng(11)
    for m in (2, 3, 4, 5):
        p = rng.uniform(0, 1, size=(m, 500)) ** rng.uniform(0.2, 6, size=(m, 500))  # many near 0 and near 1
        p[:, :40] = rng.choice([0.0, 1.0, 0.5, 1e-9], size=(m, 40))
        d = combine_danger(p)
        np.testing.assert_allclose(d, _brute_force(p), rtol=1e-12, atol=1e-17)
        # the former difference form agrees to its own round-off (about 1e-16 of the occupancies)
        np.testing.assert_allclose(d, _difference_form(p), rtol=1e-9, atol=1e-15)


def test_product_form_keeps_tiny_dangers_the_difference_form_rounds_away():
    p = np.array([[1e-10, 0.3], [1e-10, 1e-12], [0.0, 0.0]])
    d = combine_danger(p)
    np.testing.assert_allclose(d, [1e-20, 0.3e-12], rtol=1e-12)
    assert combine_danger(p, axis=0).shape == (2,)
    np.testing.assert_allclose(combine_danger(p.T, axis=1), d, rtol=0, atol=0)


def _atlas_reference(win: _Windows, group: np.ndarray, n_groups: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per group: the danger by enumeration on the bounding canvas of its windows, and its lattice origin."""
    out = {}
    for g in range(n_groups):
        ks = np.nonzero(group == g)[0]
        lo = np.min(win.i0[ks], axis=0)
        hi = np.max(win.i0[ks] + np.stack([win.cols[ks], win.rows[ks]], axis=1), axis=0)
        stack = np.zeros((len(ks), hi[1] - lo[1], hi[0] - lo[0]))
        for s, k in enumerate(ks):
            y0, x0 = win.i0[k, 1] - lo[1], win.i0[k, 0] - lo[0]
            stack[s, y0 : y0 + win.rows[k], x0 : x0 + win.cols[k]] = win.window(k)
        out[g] = (_brute_force(stack), lo)
    return out


def test_atlas_adds_the_members_rank_by_rank_as_the_definition():
    # Random windows of two sizes in groups of one to four, some certain (p = 1) cells, some
    # windows that do not meet their partner: every canvas cell must be the enumerated danger.
    rng = np.random.default_rng(5)
    sizes = rng.choice([2, 2, 2, 3, 4, 1], size=9)
    group = np.repeat(np.arange(len(sizes)), sizes)
    rng.shuffle(group)
    m = len(group)
    shape = np.where(rng.uniform(size=m) < 0.5, 0, 1)
    rows, cols = np.array([6, 9])[shape], np.array([8, 5])[shape]
    vals, base = [], np.zeros(m, dtype=np.int64)
    start = 0
    for k in range(m):
        w = rng.uniform(0, 1, (rows[k], cols[k])) ** 3
        w[rng.uniform(size=w.shape) < 0.2] = 0.0
        w[rng.uniform(size=w.shape) < 0.1] = 1.0
        vals.append(w.ravel())
        base[k] = start
        start += w.size
    i0 = rng.integers(-6, 6, (m, 2)) + 40 * group[:, None]  # groups apart; members overlap or not
    win = _Windows(np.concatenate(vals), base, rows, cols, i0)
    ref = _atlas_reference(win, group, len(sizes))
    for overlap_only in (False, True):
        danger, canvas, start_g = _atlas(win, group, len(sizes), overlap_only=overlap_only)
        for g, (d_ref, lo) in ref.items():
            (x0, y0), (w, h) = canvas[g, :2], canvas[g, 2:]
            d = danger[start_g[g] : start_g[g] + w * h].reshape(h, w)
            oy, ox = y0 - lo[1], x0 - lo[0]
            np.testing.assert_allclose(d, d_ref[oy : oy + h, ox : ox + w], rtol=1e-12, atol=1e-17)
            # a pair's canvas may be its windows' intersection: nothing outside it is dangerous
            outside = d_ref.copy()
            outside[oy : oy + h, ox : ox + w] = 0.0
            assert np.all(outside <= 1e-17)
