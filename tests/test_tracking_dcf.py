"""The correlation filter (companion/tracking/dcf.py) on synthetic feature maps: it finds a shifted
target at the right displacement, its confidence separates the target from clutter, the running
average forgets, and the shifted-label sample equals a re-centred one."""

import numpy as np
import pytest

from companion.tracking.dcf import CorrelationFilter, gaussian_label, hann2d, peak_subcell, psr


def _blob_maps(m=24, c=8, at=(0.0, 0.0), seed=0):
    """C channels of one smooth random pattern centred at ``at`` (dy, dx) cells from the centre."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(c, 5, 5))
    y, x = np.mgrid[0:m, 0:m] - m / 2
    out = np.zeros((c, m, m), np.float32)
    for k in range(c):
        for i in range(5):
            for j in range(5):
                out[k] += w[k, i, j] * np.exp(-((y - at[0] - (i - 2) * 1.5) ** 2 + (x - at[1] - (j - 2) * 1.5) ** 2) / 2.0)
    return out


def test_label_window_and_peak():
    g = gaussian_label(24, 24, 1.5)
    assert g[0, 0] == pytest.approx(1.0) and g[0, 1] == pytest.approx(g[0, -1])
    w = hann2d(24, 24)
    assert w.min() > 0 and w.max() <= 1
    r = np.roll(np.roll(g, 3, axis=0), -5, axis=1)
    dy, dx, v = peak_subcell(r)
    assert (dy, dx) == pytest.approx((3.0, -5.0), abs=1e-6) and v == pytest.approx(1.0)


@pytest.mark.parametrize("shift", [(2.0, -3.0), (-4.0, 1.0), (0.5, 0.0)])
def test_finds_the_shifted_target(shift):
    f = CorrelationFilter((24, 24), sigma_cells=1.0)
    f.learn(_blob_maps())
    r = f.respond(_blob_maps(at=shift))
    dy, dx, _ = peak_subcell(r)
    assert dy == pytest.approx(shift[0], abs=0.35) and dx == pytest.approx(shift[1], abs=0.35)


def test_confidence_separates_target_from_clutter():
    f = CorrelationFilter((24, 24), sigma_cells=1.0)
    f.learn(_blob_maps())
    on = f.respond(_blob_maps(at=(1.0, 1.0)))
    off = f.respond(_blob_maps(seed=5))  # another pattern: no target in the window
    assert psr(on) > 2 * psr(off)
    assert on.max() > 2 * off.max()


def test_shifted_label_equals_recentred_sample():
    """Learning a window whose target is d cells off-centre with the label moved by d gives the
    same filter response to a centred target as learning the centred sample (up to the window)."""
    a = CorrelationFilter((24, 24), 1.0)
    a.learn(_blob_maps(at=(3.0, -2.0)), shift_cells=(3.0, -2.0))
    r = a.respond(_blob_maps())
    dy, dx, _ = peak_subcell(r)
    assert abs(dy) < 0.5 and abs(dx) < 0.5


def test_running_average_forgets_the_old_target():
    f = CorrelationFilter((24, 24), 1.0, eta=0.5)
    f.learn(_blob_maps(seed=1))
    for _ in range(8):
        f.learn(_blob_maps(seed=2))
    assert f.respond(_blob_maps(seed=2)).max() > 3 * f.respond(_blob_maps(seed=1)).max()
    with pytest.raises(ValueError):
        f.learn(np.zeros((8, 12, 12), np.float32))
    with pytest.raises(RuntimeError):
        CorrelationFilter((24, 24), 1.0).respond(_blob_maps())
