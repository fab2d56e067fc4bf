"""A discriminative correlation filter (DCF): linear kernel, Fourier domain, learned online.

Pure numpy (no pixels, no threads): the learned-online layer (``companion.tracking.learned``) feeds
it multi-channel feature maps of a search window centred on the target and reads back where the
target is and how sure the filter is.  MOSSE / DSST form (Bolme et al. 2010, Danelljan et al. 2014),
the single-sample closed form of a ridge regression, averaged over time.

Notation (all arrays ``(C, M, N)`` or ``(M, N)``; hats are 2-D DFTs, ``*`` complex conjugate,
products element-wise):

* ``x``: the features of the training window (C channels on an M x N grid of cells), multiplied
  by a cosine (Hann) window ``c`` so that the circular DFT sees no border;
* ``y``: the desired response, a Gaussian of std ``sigma`` cells centred on the target (moved to
  the origin, where a zero displacement reads);
* the filter ``h`` minimises ``|sum_c h_c (*) x_c - y|^2 + lambda sum_c |h_c|^2`` (``(*)`` circular
  correlation); per frequency the solution is::

      H_c = A_c / B,     A_c = Y x_hat_c*,     B = sum_c |x_hat_c|^2 + lambda

  with ``lambda = reg * mean(sum_c |x_hat_c|^2)`` (relative to the features' own energy, so the
  regularisation does not depend on their scale);
* a sample whose target is displaced by ``d`` cells from the window centre is learned with the
  label moved there instead (``Y e^{-j w d}``: the shift theorem), so the window seen at detection
  is the training sample and needs no second feature pass;
* learning online (running average, rate ``eta``; the first frame sets them)::

      A <- (1 - eta) A + eta A_new,     B <- (1 - eta) B + eta B_new

* detection on a new window ``z``: ``r = real(IDFT(sum_c H_c z_hat_c))``.  The peak of ``r`` is the
  target's displacement (circular: indices past M/2 are negative), refined to sub-cell precision
  by a parabola through the peak and its neighbours;
* confidence: the peak value ``r_max`` (about 1 on the training window itself) and the
  peak-to-sidelobe ratio ``PSR = (r_max - mean(s)) / std(s)``, ``s`` = the response outside
  ``exclude`` cells of the peak (Bolme et al.: a tracked target gives a sharp, lone peak; a lost
  one a low, flat or multi-modal response).
"""

from __future__ import annotations

import numpy as np


def hann2d(m: int, n: int) -> np.ndarray:
    """(m, n) cosine window (outer product of two Hann windows, strictly positive inside)."""
    return np.outer(np.hanning(m + 2)[1:-1], np.hanning(n + 2)[1:-1]).astype(np.float32)


def gaussian_label(m: int, n: int, sigma: float) -> np.ndarray:
    """(m, n) Gaussian of std ``sigma`` cells, its peak at index (0, 0) (circularly shifted)."""
    ym = np.fft.ifftshift(np.arange(m) - m // 2)[:, None] if m else np.zeros((0, 1))
    xn = np.fft.ifftshift(np.arange(n) - n // 2)[None, :] if n else np.zeros((1, 0))
    return np.exp(-0.5 * (ym ** 2 + xn ** 2) / max(sigma, 1e-6) ** 2).astype(np.float32)


def peak_subcell(r: np.ndarray) -> tuple[float, float, float]:
    """(dy, dx, r_max): the displacement of the response's peak in cells (circular, signed), refined
    by a parabola through the peak and its two neighbours along each axis."""
    m, n = r.shape
    i, j = np.unravel_index(int(np.argmax(r)), r.shape)
    v = float(r[i, j])

    def refine(a, b, c):
        d = a - 2 * b + c
        return 0.0 if d >= 0 else float(np.clip(0.5 * (a - c) / d, -0.5, 0.5))

    di = refine(r[(i - 1) % m, j], v, r[(i + 1) % m, j])
    dj = refine(r[i, (j - 1) % n], v, r[i, (j + 1) % n])
    y = i + di
    x = j + dj
    y = y - m if y > m / 2 else y
    x = x - n if x > n / 2 else x
    return float(y), float(x), v


def psr(r: np.ndarray, exclude: int = 2) -> float:
    """Peak-to-sidelobe ratio of a response map (the sidelobe leaves out +-``exclude`` cells of the
    peak, circularly)."""
    m, n = r.shape
    i, j = np.unravel_index(int(np.argmax(r)), r.shape)
    mask = np.ones((m, n), bool)
    rows = np.arange(i - exclude, i + exclude + 1) % m
    cols = np.arange(j - exclude, j + exclude + 1) % n
    mask[np.ix_(rows, cols)] = False
    s = r[mask]
    if s.size < 2:
        return 0.0
    sd = float(s.std())
    return float((r[i, j] - s.mean()) / sd) if sd > 1e-12 else 0.0


class CorrelationFilter:
    """``CorrelationFilter(shape_mn, sigma_cells, reg, eta)``: the running-average DCF above.

    ``learn(x)`` trains (the first call initialises), ``respond(z)`` returns the response map.
    ``x`` / ``z`` are ``(C, M, N)`` feature maps, NOT yet windowed (the filter applies ``c``)."""

    def __init__(self, shape_mn: tuple[int, int], sigma_cells: float, reg: float = 1e-2, eta: float = 0.02):
        m, n = int(shape_mn[0]), int(shape_mn[1])
        self.shape = (m, n)
        self.window = hann2d(m, n)
        self.y_hat = np.fft.fft2(gaussian_label(m, n, sigma_cells))
        self.reg = float(reg)
        self.eta = float(eta)
        self.a: np.ndarray | None = None  # A_c, (C, M, N) complex
        self.b: np.ndarray | None = None  # B, (M, N) real
        self.frames = 0

    @property
    def ready(self) -> bool:
        return self.a is not None

    def _spectrum(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float32)
        if x.ndim != 3 or x.shape[1:] != self.shape:
            raise ValueError(f"features of shape {x.shape}, filter expects (C, {self.shape[0]}, {self.shape[1]})")
        return np.fft.fft2(x * self.window[None], axes=(-2, -1))

    def learn(self, x: np.ndarray, shift_cells: tuple[float, float] = (0.0, 0.0)) -> None:
        """Train on features ``x`` whose target sits ``shift_cells`` (dy, dx) from the centre."""
        self.learn_spectrum(self._spectrum(x), shift_cells)

    def learn_spectrum(self, xf: np.ndarray, shift_cells: tuple[float, float] = (0.0, 0.0)) -> None:
        """:meth:`learn` on a windowed spectrum (e.g. the last :meth:`respond`'s ``self.last_zf``)."""
        energy = (xf.real ** 2 + xf.imag ** 2).sum(axis=0)
        y_hat = self.y_hat
        dy, dx = shift_cells
        if dy or dx:
            m, n = self.shape
            wy = 2 * np.pi * np.fft.fftfreq(m)[:, None]
            wx = 2 * np.pi * np.fft.fftfreq(n)[None, :]
            y_hat = y_hat * np.exp(-1j * (wy * dy + wx * dx))
        a_new = y_hat[None] * np.conj(xf)
        b_new = energy + self.reg * float(energy.mean())
        if self.a is None or self.a.shape != a_new.shape:
            self.a, self.b = a_new, b_new
        else:
            e = self.eta
            self.a = (1 - e) * self.a + e * a_new
            self.b = (1 - e) * self.b + e * b_new
        self.frames += 1

    def respond(self, z: np.ndarray) -> np.ndarray:
        """(M, N) response to the window ``z`` (peak at the target's displacement, see module doc);
        its windowed spectrum is kept as ``last_zf`` (for :meth:`learn_spectrum`)."""
        if self.a is None:
            raise RuntimeError("respond() before learn()")
        zf = self._spectrum(z)
        self.last_zf = zf
        return np.fft.ifft2((self.a * zf).sum(axis=0) / self.b).real.astype(np.float32)
