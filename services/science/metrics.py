"""Science-camera image metrics: Strehl, residual phase variance, FWHM, encircled energy.

Conventions: PSF arrays are (Ny, Nx), row = y, column = x, point-sampled (not pixel-integrated)
and Nyquist-sampled or finer, as :class:`services.science.imaging.PSFImager` makes them. Pixel
coordinates: pixel (i, j) is at x = j, y = i. ``pixel_scale`` is any angular unit per pixel
(rad, arcsec, λ/D); lengths returned are in that unit.

Sub-pixel accuracy comes from band-limited (Fourier) interpolation: a PSF of a pupil of n
pixels, sampled on an N ≥ 2n − 1 grid by an FFT, is exactly the trigonometric polynomial

    I(x, y) = Re (1/(Nx Ny)) Σ_k OTF[k] e^{2πi (fx x + fy y)},  OTF = DFT(psf), f = k/N (cyc/px),

so evaluating that sum off the grid (a matrix Fourier transform, MFT) reproduces the continuous
PSF with no interpolation error. For a real detector image (not band-limited) it is the usual
sinc interpolation.

Notes
-----
Definitions:

* FWHM (``fwhm``): the continuous peak (x0, y0, I0) is found on the interpolant; along 360
  azimuths the first radius r(φ) where I drops to I0/2 is found (MFT-zoomed grid at 1/8 pixel,
  cubic spline, samples every 1/32 pixel along the ray, then 32 sub-steps in the bracket and
  linear interpolation: discretisation error < 1e-5 relative at Nyquist). Default ``method="area"``:
  FWHM = 2 √⟨r²⟩_φ, the diameter of the circle with the same area as the (star-shaped,
  connected) half-maximum region around the peak; ``method="mean"``: FWHM = 2 ⟨r⟩_φ.
  Both equal the 1-D FWHM for a circularly symmetric PSF.
* Encircled energy (``encircled_energy``/``encircled_energy_radius``): exact for the
  band-limited continuous PSF over a disc of radius R (pixels) about the centre c,
  EE(R) = [Σ_k OTF[k] e^{2πi f·c} R J1(2π|f|R)/|f|] / (Nx Ny Σ psf), the f = 0 term being
  πR² OTF[0] (∫_disc e^{2πi f·u} d²u = R J1(2π|f|R)/|f|), i.e. the fraction of the total
  energy of the (periodic) PSF inside the disc, for R ≤ min(Nx, Ny)/2. Centre: the intensity
  centroid by default, or the continuous peak, or a given (x, y).
"""

from __future__ import annotations

import numpy as np

# scipy's modules are imported where used: validating a manifest imports this module (through the
# science stage) and needs none of them (docs/startup.md)

__all__ = [
    "BandLimitedPSF",
    "centroid",
    "encircled_energy",
    "encircled_energy_radius",
    "fwhm",
    "peak_position",
    "radial_profile",
    "residual_phase_variance",
    "strehl_from_peak",
    "strehl_on_axis",
    "ResidualVariances",
    "TipTilt",
]


def strehl_from_peak(psf: np.ndarray, diffraction_psf: np.ndarray) -> float:
    """Return the *peak* Strehl ratio max(psf)/max(diffraction_psf).

    The right figure for one short exposure (its peak wherever the image wandered); for a long
    exposure it is biased high: the largest pixel of a finite sum of frames picks the upward
    fluctuations of speckle and image wander (use :func:`strehl_on_axis`).

    Parameters
    ----------
    psf : ndarray, shape (N, N)
        The PSF.
    diffraction_psf : ndarray, shape (N, N)
        The diffraction-limited PSF, same sampling and same normalisation as ``psf`` (e.g. unit
        sum, as PSFImager makes them).

    Returns
    -------
    float
        The peak Strehl ratio (dimensionless).

    Raises
    ------
    ValueError
        If the shapes differ.
    """
    if psf.shape != diffraction_psf.shape:
        raise ValueError(f"shapes differ: {psf.shape} vs {diffraction_psf.shape}")
    return float(np.max(psf)) / float(np.max(diffraction_psf))


def strehl_on_axis(psf: np.ndarray, diffraction_psf: np.ndarray) -> float:
    """Return the Strehl ratio psf(0)/diffraction_psf(0) at the optical axis.

    psf(0) = Σ OTF / N² is linear in the frames, so the value of a long exposure of K frames is
    an unbiased estimate of the long-exposure Strehl ∫ OTF_LE / ∫ OTF_tel (the theory's
    definition, :mod:`aosim.optics.long_exposure`) for any K, where the peak
    (:func:`strehl_from_peak`) is biased high by the exposure's residual fluctuations (+20 % for
    single 10 s uncorrected glao-8m exposures, docs/studies.md).

    Parameters
    ----------
    psf : ndarray, shape (N, N)
        The PSF, the axis (zero spatial frequency) at pixel (N//2, N//2) as PSFImager makes it.
    diffraction_psf : ndarray, shape (N, N)
        The diffraction-limited PSF, same sampling, normalisation and axis as ``psf``.

    Returns
    -------
    float
        The on-axis Strehl ratio (dimensionless).

    Raises
    ------
    ValueError
        If the shapes differ.
    """
    if psf.shape != diffraction_psf.shape:
        raise ValueError(f"shapes differ: {psf.shape} vs {diffraction_psf.shape}")
    cy, cx = psf.shape[0] // 2, psf.shape[1] // 2
    return float(psf[cy, cx]) / float(diffraction_psf[cy, cx])


def residual_phase_variance(opd_m: np.ndarray, pupil: np.ndarray, wavelength_m: float) -> float:
    """Return the piston-removed phase variance over the pupil.

    σ² = Σ w (φ − φ̄)² / Σ w with φ = 2π OPD/λ and φ̄ the weighted mean (float64 sums).

    Parameters
    ----------
    opd_m : ndarray, shape (n, n)
        OPD (m).
    pupil : ndarray, shape (n, n)
        Transmission w, used as weight (usually 0/1).
    wavelength_m : float
        Wavelength λ (m) at which the phase is taken.

    Returns
    -------
    float
        Phase variance σ² (rad²).
    """
    w = np.asarray(pupil, dtype=np.float64)
    phi = np.asarray(opd_m, dtype=np.float64) * (2.0 * np.pi / wavelength_m)
    sw = w.sum()
    mean = (w * phi).sum() / sw
    return float((w * (phi - mean) ** 2).sum() / sw)


class ResidualVariances:
    """Piston-removed and tip-tilt-removed OPD variances of several maps, from four weighted sums each.

    For each OPD map φ (m): with w the pupil weights, m = Σ w φ / Σ w, the piston-removed variance is
    σ² = Σ w φ² / Σ w − m², and the tip-tilt part σ²_TT = sᵀ C⁻¹ s (s the weighted covariances of φ
    with x = column and y = row, C that of (x, y)), as :class:`TipTilt`. The sums are float64
    sums of products with the basis [w, w·(x − x̄), w·(y − ȳ)] (built here), map by map;
    the rounding of Σ w φ² − m² Σ w is about n² · 1e-16 · (1 + m²/σ²) relative at worst (sums of n²
    terms), below 1e-8 even for n = 128 and a piston 100 × the residual rms (tested to 1e-9 for a
    piston 30 × the rms). Cost per call O(T n²), work arrays O(T n²) float64, made on the
    first call of each T.

    Parameters
    ----------
    pupil : ndarray, shape (n, n)
        Transmission w, used as weight (usually 0/1), with at least one pixel > 0.
    """

    def __init__(self, pupil: np.ndarray):
        w = np.asarray(pupil, dtype=np.float64)
        rows, cols = np.indices(w.shape, dtype=np.float64)
        self.sw = float(w.sum())
        xm, ym = float((w * cols).sum()) / self.sw, float((w * rows).sum()) / self.sw
        dx, dy = cols - xm, rows - ym
        self._w = w.ravel()
        self._basis = np.stack([self._w, (w * dx).ravel(), (w * dy).ravel()])  # (3, n²)
        c = np.array([[(w * dx * dx).sum(), (w * dx * dy).sum()], [(w * dx * dy).sum(), (w * dy * dy).sum()]])
        self._cinv = np.linalg.inv(c / self.sw)
        self._phi: np.ndarray | None = None

    def __call__(self, opds_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return each map's piston-removed and tip-tilt-removed OPD variance.

        Parameters
        ----------
        opds_m : ndarray of float32, shape (T, n, n)
            OPD maps (m) over this pupil.

        Returns
        -------
        piston_removed : ndarray of float64, shape (T,)
            σ² (m²), ≥ 0.
        tip_tilt_removed : ndarray of float64, shape (T,)
            σ² − σ²_TT (m²), ≥ 0.
        """
        T = opds_m.shape[0]
        if self._phi is None or self._phi.shape[0] != T:
            self._phi = np.empty((T, self._w.size))
        phi = self._phi
        phi[...] = opds_m.reshape(T, -1)  # float32 → float64, exact
        # einsum's own loops, not a BLAS product: each map's sums are then the same bits whatever the
        # other maps are (a science camera split by targets gives the figures of the whole)
        sums = np.empty((T, 4))
        sums[:, :3] = np.einsum("tp,rp->tr", phi, self._basis)  # Σ w φ, Σ w (x − x̄) φ, Σ w (y − ȳ) φ
        sums[:, 3] = np.einsum("tp,tp,p->t", phi, phi, self._w)  # Σ w φ²
        sums /= self.sw
        mean = sums[:, 0]
        piston_removed = np.maximum(sums[:, 3] - mean * mean, 0.0)
        s = sums[:, 1:3]
        tip_tilt = np.einsum("ti,ij,tj->t", s, self._cinv, s)
        return piston_removed, np.maximum(piston_removed - tip_tilt, 0.0)


class TipTilt:
    """Compute the tip-tilt part of the piston-removed OPD variance over a pupil, cheaply.

    Parameters
    ----------
    pupil : ndarray, shape (n, n)
        Transmission w, used as weights.

    Notes
    -----
    For an OPD φ (m) the best-fitting plane a·x + b·y + c (w-weighted least squares, x = column,
    y = row in pixels) explains the variance σ²_TT = sᵀ C⁻¹ s (m²), s = [cov_w(x, φ), cov_w(y, φ)],
    C the w-weighted covariance of (x, y); the tip-tilt-removed variance is the piston-removed
    variance minus σ²_TT. Cost per call: one float32 product w·φ and its row and column sums
    (float64); memory O(n).
    """

    def __init__(self, pupil: np.ndarray):
        w = np.asarray(pupil, dtype=np.float64)
        n = w.shape[0]
        self.w32 = w.astype(np.float32)
        self.c = np.arange(n, dtype=np.float64)
        self.sw = w.sum()
        wx, wy = w.sum(axis=0), w.sum(axis=1)  # column and row sums
        self.xm, self.ym = wx @ self.c / self.sw, wy @ self.c / self.sw
        cxx = wx @ (self.c - self.xm) ** 2 / self.sw
        cyy = wy @ (self.c - self.ym) ** 2 / self.sw
        cxy = (self.c - self.ym) @ w @ (self.c - self.xm) / self.sw
        self.cinv = np.linalg.inv(np.array([[cxx, cxy], [cxy, cyy]]))
        self._u = np.empty((n, n), dtype=np.float32)

    def variance(self, opd_m: np.ndarray) -> float:
        """Return the tip-tilt variance σ²_TT of one OPD map (see the class Notes).

        Parameters
        ----------
        opd_m : ndarray of float32, shape (n, n)
            OPD (m) over this pupil.

        Returns
        -------
        float
            σ²_TT (m²), ≥ 0.
        """
        np.multiply(opd_m, self.w32, out=self._u)
        col = self._u.sum(axis=0, dtype=np.float64)
        row = self._u.sum(axis=1, dtype=np.float64)
        s0 = col.sum()
        s = np.array([col @ self.c - self.xm * s0, row @ self.c - self.ym * s0]) / self.sw
        return float(max(s @ self.cinv @ s, 0.0))


def centroid(psf: np.ndarray) -> tuple[float, float]:
    """Return the intensity centroid of a PSF (float64 sums).

    Parameters
    ----------
    psf : ndarray, shape (Ny, Nx)
        The image, row = y.

    Returns
    -------
    x : float
        Centroid column (pixels).
    y : float
        Centroid row (pixels).
    """
    p = np.asarray(psf, dtype=np.float64)
    s = p.sum()
    y = np.arange(p.shape[0], dtype=np.float64)
    x = np.arange(p.shape[1], dtype=np.float64)
    return float((p.sum(axis=0) * x).sum() / s), float((p.sum(axis=1) * y).sum() / s)


class BandLimitedPSF:
    """Band-limited (trigonometric) interpolant of a sampled PSF; see the module docstring.

    ``grid(xs, ys)`` gives the values on a grid of pixel coordinates (an MFT: two small matrix
    products); ``at(x, y)`` one value.

    Parameters
    ----------
    psf : ndarray, shape (Ny, Nx)
        The sampled PSF, row = y.

    Attributes
    ----------
    shape : tuple of int
        (Ny, Nx).
    otf : ndarray of complex128, shape (Ny, Nx)
        DFT of ``psf``.
    fy, fx : ndarray of float64, shapes (Ny,) and (Nx,)
        DFT frequencies (cycles per pixel).
    total : float
        Σ psf.

    Raises
    ------
    ValueError
        If ``psf`` is not 2-D.
    """

    def __init__(self, psf: np.ndarray):
        p = np.asarray(psf, dtype=np.float64)
        if p.ndim != 2:
            raise ValueError(f"psf must be 2-D, got shape {p.shape}")
        self.shape = p.shape
        self.otf = np.fft.fft2(p)
        self.fy = np.fft.fftfreq(p.shape[0])  # cycles per pixel
        self.fx = np.fft.fftfreq(p.shape[1])
        self.total = float(p.sum())
        self._norm = 1.0 / (p.shape[0] * p.shape[1])

    def grid(self, xs, ys) -> np.ndarray:
        """Evaluate the interpolant on the grid ``xs`` × ``ys``.

        Parameters
        ----------
        xs : array_like of float, shape (Mx,)
            Column coordinates x (pixels).
        ys : array_like of float, shape (My,)
            Row coordinates y (pixels).

        Returns
        -------
        ndarray of float64, shape (My, Mx)
            Interpolated PSF (same units as ``psf``), row = y.
        """
        xs = np.asarray(xs, dtype=np.float64)
        ys = np.asarray(ys, dtype=np.float64)
        ey = np.exp(2j * np.pi * ys[:, None] * self.fy[None, :])
        ex = np.exp(2j * np.pi * self.fx[:, None] * xs[None, :])
        return ((ey @ self.otf) @ ex).real * self._norm

    def at(self, x: float, y: float) -> float:
        """Evaluate the interpolant at one point.

        Parameters
        ----------
        x : float
            Column coordinate (pixels).
        y : float
            Row coordinate (pixels).

        Returns
        -------
        float
            Interpolated PSF value (same units as ``psf``).
        """
        return float(self.grid(np.array([x]), np.array([y]))[0, 0])


def peak_position(psf: np.ndarray, interp: BandLimitedPSF | None = None) -> tuple[float, float, float]:
    """Return the continuous peak of the band-limited PSF.

    Parameters
    ----------
    psf : ndarray, shape (Ny, Nx)
        The PSF, row = y.
    interp : BandLimitedPSF, optional
        Interpolant of ``psf`` to reuse; built here if None.

    Returns
    -------
    x : float
        Peak column (pixels).
    y : float
        Peak row (pixels).
    value : float
        Peak value (same units as ``psf``).
    """
    interp = interp or BandLimitedPSF(psf)
    iy, ix = np.unravel_index(int(np.argmax(psf)), psf.shape)
    xs = ix + np.linspace(-1.0, 1.0, 41)
    ys = iy + np.linspace(-1.0, 1.0, 41)
    g = interp.grid(xs, ys)
    jy, jx = np.unravel_index(int(np.argmax(g)), g.shape)
    import scipy.optimize

    res = scipy.optimize.minimize(
        lambda v: -interp.at(v[0], v[1]),
        x0=np.array([xs[jx], ys[jy]]),
        method="Nelder-Mead",
        options=dict(xatol=1e-6, fatol=1e-14 * max(abs(g.max()), 1e-300), maxiter=400),
    )
    x0, y0 = float(res.x[0]), float(res.x[1])
    return x0, y0, -float(res.fun)


def _zoom(interp, x0, y0, half_width, step):
    m = int(np.ceil(half_width / step))
    offs = np.arange(-m, m + 1) * step
    g = interp.grid(x0 + offs, y0 + offs)
    import scipy.ndimage

    return scipy.ndimage.spline_filter(g, order=3, mode="mirror"), m


def _ray_values(coeffs, m, step, radii, phis):
    """Cubic-spline values on rays from the zoom centre: (len(phis), len(radii))."""
    xx = m + (radii[None, :] * np.cos(phis)[:, None]) / step
    yy = m + (radii[None, :] * np.sin(phis)[:, None]) / step
    import scipy.ndimage

    v = scipy.ndimage.map_coordinates(coeffs, [yy.ravel(), xx.ravel()], order=3, mode="mirror", prefilter=False)
    return v.reshape(xx.shape)


def half_max_radii(psf: np.ndarray, n_azimuths: int = 360, zoom_step_px: float = 0.125):
    """Return the half-maximum crossing radii r(φ) of the PSF core.

    r(φ) is the first radius, going out from the continuous peak, where the band-limited PSF
    falls to half its peak value.

    Parameters
    ----------
    psf : ndarray, shape (Ny, Nx)
        The PSF, row = y.
    n_azimuths : int, default 360
        Number of azimuths φ = 2π k / n_azimuths, measured from +x towards +y.
    zoom_step_px : float, default 0.125
        Step of the MFT-zoomed grid (pixels); made coarser where needed to keep that grid at
        most ~800 points across.

    Returns
    -------
    radii : ndarray of float64, shape (n_azimuths,)
        r(φ) (pixels).
    peak : tuple of float
        (x0, y0, peak value): the continuous peak (pixels, pixels, PSF units).

    Raises
    ------
    ValueError
        If the half maximum is not reached within half the array around the peak.
    """
    interp = BandLimitedPSF(psf)
    x0, y0, pk = peak_position(psf, interp)
    half = 0.5 * pk
    r_est = max(1.0, np.sqrt(np.count_nonzero(psf >= half) / np.pi))
    half_width = 1.6 * r_est + 2.0
    phis = np.arange(n_azimuths) * (2 * np.pi / n_azimuths)
    limit = 0.5 * min(psf.shape)
    while True:
        step = max(zoom_step_px, 2 * half_width / 800.0)
        coeffs, m = _zoom(interp, x0, y0, half_width, step)
        dr = step / 4.0
        radii = np.arange(0.0, m * step, dr)
        v = _ray_values(coeffs, m, step, radii, phis)
        below = v < half
        if np.all(below.any(axis=1)):
            break
        if half_width >= limit:
            raise ValueError("half maximum not reached within half the array around the peak")
        half_width = min(2.0 * half_width, limit)
    j = np.argmax(below, axis=1)  # first sample below half max, ≥ 1
    # refine inside each ray's bracket [r_{j−1}, r_j] on 33 points, then linear interpolation
    t = np.linspace(0.0, 1.0, 33)
    r_fine = radii[j - 1][:, None] + dr * t[None, :]  # (n_azimuths, 33)
    xx = m + r_fine * np.cos(phis)[:, None] / step
    yy = m + r_fine * np.sin(phis)[:, None] / step
    import scipy.ndimage

    vf = scipy.ndimage.map_coordinates(
        coeffs, [yy.ravel(), xx.ravel()], order=3, mode="mirror", prefilter=False
    ).reshape(r_fine.shape)
    vf[:, -1] = np.minimum(vf[:, -1], half - 1e-300)  # the bracket's end is below half max
    k = np.argmax(vf < half, axis=1)
    k = np.maximum(k, 1)
    rows = np.arange(n_azimuths)
    v1, v0 = vf[rows, k], vf[rows, k - 1]
    frac = np.where(v0 != v1, (v0 - half) / (v0 - v1), 0.5)
    r = r_fine[rows, k - 1] + (dr / 32.0) * frac
    return r, (x0, y0, pk)


def fwhm(psf: np.ndarray, pixel_scale: float = 1.0, method: str = "area") -> float:
    """Return the full width at half maximum of a 2-D PSF.

    Accuracy on a Nyquist-sampled Airy pattern: better than 1e-4 relative.

    Parameters
    ----------
    psf : ndarray, shape (Ny, Nx)
        The PSF, row = y.
    pixel_scale : float, default 1.0
        Angular size of a pixel, in any unit (rad, arcsec, λ/D).
    method : {"area", "mean"}, default "area"
        ``"area"``: diameter of the circle with the area of the half-maximum region,
        2 √⟨r(φ)²⟩; ``"mean"``: 2 ⟨r(φ)⟩, r(φ) from :func:`half_max_radii`.

    Returns
    -------
    float
        FWHM in the unit of ``pixel_scale``.

    Raises
    ------
    ValueError
        If ``method`` is unknown, or the half maximum is not reached (:func:`half_max_radii`).
    """
    r, _ = half_max_radii(psf)
    if method == "area":
        d = 2.0 * np.sqrt(np.mean(r**2))
    elif method == "mean":
        d = 2.0 * np.mean(r)
    else:
        raise ValueError(f"method must be 'area' or 'mean', got {method!r}")
    return float(d * pixel_scale)


def _centre(psf, centre, interp):
    if isinstance(centre, str):
        if centre == "centroid":
            return centroid(psf)
        if centre == "peak":
            x0, y0, _ = peak_position(psf, interp)
            return x0, y0
        raise ValueError(f"centre must be 'centroid', 'peak' or (x, y), got {centre!r}")
    x0, y0 = centre
    return float(x0), float(y0)


def radial_profile(
    psf: np.ndarray,
    pixel_scale: float = 1.0,
    r_max: float | None = None,
    step: float | None = None,
    centre="peak",
    n_azimuths: int = 360,
):
    """Return the azimuthally averaged profile of the band-limited PSF.

    Parameters
    ----------
    psf : ndarray, shape (Ny, Nx)
        The PSF, row = y.
    pixel_scale : float, default 1.0
        Angular size of a pixel, in any unit (rad, arcsec, λ/D).
    r_max : float, optional
        Largest radius, in ``pixel_scale`` units; default 8 pixels.
    step : float, optional
        Radius step, in ``pixel_scale`` units; default 1/64 pixel.
    centre : {"peak", "centroid"} or tuple of float, default "peak"
        As in :func:`encircled_energy`: the continuous peak, the intensity centroid, or (x, y)
        in pixels.
    n_azimuths : int, default 360
        Number of azimuths averaged at each radius.

    Returns
    -------
    r : ndarray of float64, shape (M,)
        Radii 0, step, …, r_max, in ``pixel_scale`` units.
    profile : ndarray of float64, shape (M,)
        Mean PSF on each circle, in PSF units (same normalisation as ``psf``).

    Raises
    ------
    ValueError
        If ``centre`` is neither "centroid", "peak" nor (x, y).
    """
    interp = BandLimitedPSF(psf)
    x0, y0 = _centre(psf, centre, interp)
    r_max_px = 8.0 if r_max is None else r_max / pixel_scale
    dr_px = 1.0 / 64 if step is None else step / pixel_scale
    zstep = 0.125
    coeffs, m = _zoom(interp, x0, y0, r_max_px + 1.0, zstep)
    radii = np.arange(0.0, r_max_px + 0.5 * dr_px, dr_px)
    phis = np.arange(n_azimuths) * (2 * np.pi / n_azimuths)
    prof = _ray_values(coeffs, m, zstep, radii, phis).mean(axis=0)
    return radii * pixel_scale, prof


class _EE:
    """EE(R) of the band-limited PSF about a centre: the exact sum over the whole OTF grid."""

    def __init__(self, psf, centre):
        interp = BandLimitedPSF(psf)
        x0, y0 = _centre(psf, centre, interp)
        self.centre = (x0, y0)
        fy, fx = np.meshgrid(interp.fy, interp.fx, indexing="ij")
        self.f = np.hypot(fx, fy)
        self.coef = (interp.otf * np.exp(2j * np.pi * (fx * x0 + fy * y0))).real * interp._norm
        self.f[0, 0] = 1.0  # placeholder; the f = 0 term is πR² exactly
        self.total = interp.otf[0, 0].real
        self.r_lim = 0.5 * min(psf.shape)

    def __call__(self, r):
        if r <= 0:
            return 0.0
        import scipy.special

        k = r * scipy.special.j1(2 * np.pi * self.f * r) / self.f
        k[0, 0] = np.pi * r * r
        return float((self.coef * k).sum() / self.total)


class _BinnedEE:
    """EE(R) of the band-limited PSF from the OTF binned in |f|, for PSFs too large for :class:`_EE`.

    The kernel h(f, R) = R J1(2πfR)/f is expanded to first order about each bin's centre f_b:
    EE(R) = Σ_b [C_b h(f_b) + C'_b ∂h/∂f(f_b)] / total, C_b = Σ_{k∈b} c_k, C'_b = Σ_{k∈b} c_k (f_k − f_b),
    with bins of width δ = 1/(64 N) cycles/px: the neglected second-order term is below
    ½ (π δ R)² ≈ 3·10⁻⁴ even at R = N/2 and ~10⁻⁷ at the radii of interest (R ≲ N/40). One real
    FFT (N × (N/2+1) complex128) and row-chunked binning: memory ~1.5 N² · 8 bytes, and each EE
    evaluation costs ~0.7·64 N Bessel values instead of N².
    """

    def __init__(self, psf, centre):
        p = np.asarray(psf, dtype=np.float64)
        ny, nx = p.shape
        self.centre = _centre(psf, centre, None)
        import scipy.fft

        otf = scipy.fft.rfft2(p)  # (ny, nx//2 + 1)
        fy = np.fft.fftfreq(ny)
        fx = np.fft.rfftfreq(nx)
        weight = np.full(fx.shape, 2.0)  # Hermitian half: interior columns stand for two
        weight[0] = 1.0
        if nx % 2 == 0:
            weight[-1] = 1.0
        norm = 1.0 / (nx * ny)
        self.delta = delta = 1.0 / (64 * max(nx, ny))
        n_bins = int(np.ceil(np.hypot(0.5, 0.5) / delta)) + 2
        c0 = np.zeros(n_bins)
        c1 = np.zeros(n_bins)
        ramp_x = np.exp(2j * np.pi * fx * self.centre[0])
        for r0 in range(0, ny, 256):
            rows = slice(r0, min(r0 + 256, ny))
            f = np.hypot(fy[rows, None], fx[None, :])
            coef = (otf[rows] * ramp_x[None, :] * np.exp(2j * np.pi * fy[rows, None] * self.centre[1])).real
            coef *= weight[None, :] * norm
            b = np.floor(f / delta).astype(np.intp)
            c0 += np.bincount(b.ravel(), coef.ravel(), n_bins)
            c1 += np.bincount(b.ravel(), (coef * (f - (b + 0.5) * delta)).ravel(), n_bins)
        self.total = float(otf[0, 0].real)
        # the f = 0 coefficient sits in bin 0 with f − f_b = −δ/2: keep it apart (its kernel is πR²)
        self.c_dc = float(otf[0, 0].real) * norm
        c0[0] -= self.c_dc
        c1[0] += self.c_dc * 0.5 * delta
        self.fb = (np.arange(n_bins) + 0.5) * delta
        self.c0, self.c1 = c0, c1
        self.r_lim = 0.5 * min(ny, nx)

    def __call__(self, r):
        if r <= 0:
            return 0.0
        x = 2 * np.pi * self.fb * r
        import scipy.special

        h = r * scipy.special.j1(x) / self.fb
        # ∂h/∂f = R (2πR J1'(x) f − J1(x)) / f², J1'(x) = J0(x) − J1(x)/x
        dh = (
            r
            * (2 * np.pi * r * (scipy.special.j0(x) - scipy.special.j1(x) / x) * self.fb - scipy.special.j1(x))
            / self.fb**2
        )
        return float((np.pi * r * r * self.c_dc + self.c0 @ h + self.c1 @ dh) / self.total)


#: PSFs with more pixels than this use the binned EE (the exact sum needs ~5 N² · 8 bytes and N² Bessel values per radius).
BINNED_EE_ABOVE = 4096 * 4096


def _ee_of(psf, centre):
    return _BinnedEE(psf, centre) if np.size(psf) > BINNED_EE_ABOVE else _EE(psf, centre)


def encircled_energy(psf: np.ndarray, radii, pixel_scale: float = 1.0, centre="centroid") -> np.ndarray:
    """Return the fraction of Σ psf inside discs about a centre.

    Exact for the band-limited continuous PSF (see the module docstring). PSFs of more than
    ``BINNED_EE_ABOVE`` pixels use the OTF binned in |f| (relative error below ~3·10⁻⁴ at
    R = N/2, ~10⁻⁷ for R ≲ N/40).

    Parameters
    ----------
    psf : ndarray, shape (Ny, Nx)
        The PSF, row = y.
    radii : float or array_like of float
        Disc radii, in ``pixel_scale`` units, up to min(Ny, Nx)/2 pixels.
    pixel_scale : float, default 1.0
        Angular size of a pixel, in any unit (rad, arcsec, λ/D).
    centre : {"centroid", "peak"} or tuple of float, default "centroid"
        The intensity centroid, the continuous peak, or (x, y) in pixels.

    Returns
    -------
    ndarray of float64
        Encircled-energy fraction for each radius, the shape of ``radii`` (a scalar for a
        scalar).

    Raises
    ------
    ValueError
        If a radius is beyond half the array, or ``centre`` is not understood.
    """
    ee = _ee_of(psf, centre)
    r = np.atleast_1d(np.asarray(radii, dtype=np.float64)) / pixel_scale
    if np.any(r > ee.r_lim):
        raise ValueError(f"radius beyond half the array ({ee.r_lim} pixels)")
    out = np.array([ee(v) for v in r.ravel()]).reshape(r.shape)
    return out if np.ndim(radii) else out[0]


def encircled_energy_radius(
    psf: np.ndarray, pixel_scale: float = 1.0, fraction: float = 0.5, centre="centroid"
) -> float:
    """Return the radius of the disc holding ``fraction`` of Σ psf.

    EE(R) as in :func:`encircled_energy` (exact band-limited), solved by Brent's method to
    1e-6 pixel.

    Parameters
    ----------
    psf : ndarray, shape (Ny, Nx)
        The PSF, row = y.
    pixel_scale : float, default 1.0
        Angular size of a pixel, in any unit (rad, arcsec, λ/D).
    fraction : float, default 0.5
        Energy fraction, 0 < fraction < 1.
    centre : {"centroid", "peak"} or tuple of float, default "centroid"
        As in :func:`encircled_energy`.

    Returns
    -------
    float
        Radius in ``pixel_scale`` units.

    Raises
    ------
    ValueError
        If ``fraction`` is not in (0, 1), is not reached within min(Ny, Nx)/2 pixels, or
        ``centre`` is not understood.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    ee = _ee_of(psf, centre)
    # bracket on a coarse geometric grid, then Brent (EE is monotonic for a PSF that is
    # |field|², whose band-limited interpolant is non-negative everywhere)
    grid = np.geomspace(0.05, ee.r_lim, 24)
    vals = [ee(r) for r in grid]
    idx = next((i for i, v in enumerate(vals) if v >= fraction), None)
    if idx is None:
        raise ValueError(f"encircled energy {fraction} not reached within {ee.r_lim} pixels")
    lo = 0.0 if idx == 0 else grid[idx - 1]
    import scipy.optimize

    r = scipy.optimize.brentq(lambda v: ee(v) - fraction, lo, grid[idx], xtol=1e-6)
    return float(r * pixel_scale)
