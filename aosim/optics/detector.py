"""Wavefront-sensor detector: photometry and noise (no I/O; every draw from a passed Generator).

Photometry (all "photons" are detected photo-electrons: put the quantum efficiency in the
throughput)
-----------------------------------------------------------------------------------------
* Star: N_ph = Z · 10^(−0.4 m) · τ · t · A   photons per sub-aperture per frame, with
  Z   zero point: photons s⁻¹ m⁻² of a magnitude-0 star, already integrated over the WFS band
      (Z = ∫ F_λ(λ)/(hc/λ) dλ over the band; the bandwidth lives only here — e.g. ≈ 1e10
      photons s⁻¹ m⁻² for a ~300 nm wide visible band; supply the value for your band),
  m   guide-star magnitude in that band,
  τ   end-to-end throughput (telescope × WFS optics × QE), dimensionless,
  t   integration time (s),
  A   collecting area (m²): a full sub-aperture d²; the WFS scales by the illuminated fraction.
* Sky: B_px = Z · 10^(−0.4 μ) · τ · t · A · s²   photons per pixel per frame, with μ the sky
  surface brightness (mag arcsec⁻²) in the same band and zero point, s the pixel scale
  (arcsec); equivalently pass a sky flux S (photons s⁻¹ m⁻² arcsec⁻²): B_px = S · τ · t · A · s².

Noise (``Detector.expose``), per pixel, in e⁻
---------------------------------------------
  λ = spot + b · f + dark        (expected e⁻: f = illuminated fraction of the sub-aperture,
                                  b = sky background e⁻/pixel of a full sub-aperture)
  n = Poisson(λ) + N(0, σ_r²)    (photon + background shot noise, Gaussian read noise)
  optional quantisation: ADU = clip(round(n / g) + bias, 0, 2^bits − 1), n = (ADU − bias) · g
  returned: n − (b · f + dark) if ``subtract_background`` (the known mean level), else n.
With ``noise=False`` the expected image λ (minus the mean level) is returned, untouched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def star_photons(
    magnitude: float, zero_point_ph_s_m2: float, integration_time_s: float, area_m2: float, throughput: float = 1.0
) -> float:
    """Return the detected photons per frame from a star: Z·10^(−0.4 m)·τ·t·A (see module doc).

    Parameters
    ----------
    magnitude : float
        Guide-star magnitude m in the band.
    zero_point_ph_s_m2 : float
        Zero point Z: photons s⁻¹ m⁻² of a magnitude-0 star, integrated over the band.
    integration_time_s : float
        Integration time t (s).
    area_m2 : float
        Collecting area A (m²).
    throughput : float, default 1.0
        End-to-end throughput τ, QE included (dimensionless).

    Returns
    -------
    float
        Detected photons (photo-electrons) per frame.
    """
    return (
        float(zero_point_ph_s_m2)
        * 10.0 ** (-0.4 * float(magnitude))
        * float(throughput)
        * float(integration_time_s)
        * float(area_m2)
    )


def sky_photons_per_pixel(
    pixel_scale_arcsec: float,
    integration_time_s: float,
    area_m2: float,
    throughput: float = 1.0,
    sky_mag_arcsec2: float | None = None,
    zero_point_ph_s_m2: float | None = None,
    sky_ph_s_m2_arcsec2: float | None = None,
) -> float:
    """Return the detected sky photons per pixel per frame (see module doc).

    Give either ``sky_ph_s_m2_arcsec2`` or ``sky_mag_arcsec2`` with ``zero_point_ph_s_m2``.

    Parameters
    ----------
    pixel_scale_arcsec : float
        Pixel scale s (arcsec/pixel).
    integration_time_s : float
        Integration time t (s).
    area_m2 : float
        Collecting area A (m²): a full sub-aperture d².
    throughput : float, default 1.0
        End-to-end throughput τ (dimensionless).
    sky_mag_arcsec2 : float, optional
        Sky surface brightness μ (mag arcsec⁻²) in the band of ``zero_point_ph_s_m2``.
    zero_point_ph_s_m2 : float, optional
        Zero point Z (photons s⁻¹ m⁻² of a magnitude-0 source).
    sky_ph_s_m2_arcsec2 : float, optional
        Sky flux S (photons s⁻¹ m⁻² arcsec⁻²); takes precedence over the magnitude.

    Returns
    -------
    float
        Detected sky photons (photo-electrons) per pixel per frame.

    Raises
    ------
    ValueError
        When neither the flux nor the magnitude with a zero point is given.
    """
    if sky_ph_s_m2_arcsec2 is None:
        if sky_mag_arcsec2 is None or zero_point_ph_s_m2 is None:
            raise ValueError("give sky_ph_s_m2_arcsec2, or sky_mag_arcsec2 with zero_point_ph_s_m2")
        sky_ph_s_m2_arcsec2 = float(zero_point_ph_s_m2) * 10.0 ** (-0.4 * float(sky_mag_arcsec2))
    return (
        float(sky_ph_s_m2_arcsec2)
        * float(throughput)
        * float(integration_time_s)
        * float(area_m2)
        * float(pixel_scale_arcsec) ** 2
    )


@dataclass
class Detector:
    """Per-pixel detector noise model (module doc has the formulas).

    Parameters
    ----------
    read_noise_e : float, default 0.0
        Gaussian read noise σ_r, e⁻ rms per pixel per frame.
    background_e_per_px : float, default 0.0
        Sky background b, e⁻ per pixel per frame for a fully illuminated sub-aperture (scaled by
        each sub-aperture's illuminated fraction f).
    dark_e_per_px : float, default 0.0
        Dark current, e⁻ per pixel per frame (not scaled by f).
    photon_noise : bool, default True
        Draw Poisson noise on spot + background + dark.
    gain_e_per_adu : float, optional
        ADU conversion gain g (e⁻/ADU); None → no quantisation.
    bits : int, optional
        ADC depth (ADU range 0 … 2^bits − 1) when quantising; None → no upper clip.
    bias_adu : float, default 0.0
        Offset (ADU) added before clipping at 0 (lets negative read noise survive).
    subtract_background : bool, default True
        Subtract the known mean level b·f + dark from the output.
    """

    read_noise_e: float = 0.0
    background_e_per_px: float = 0.0
    dark_e_per_px: float = 0.0
    photon_noise: bool = True
    gain_e_per_adu: float | None = None
    bits: int | None = None
    bias_adu: float = 0.0
    subtract_background: bool = True

    def mean_level(self, fraction: np.ndarray | float = 1.0) -> np.ndarray:
        """Return the expected background + dark level.

        Parameters
        ----------
        fraction : float or ndarray, shape (B,), default 1.0
            Illuminated fraction f per sub-aperture (dimensionless).

        Returns
        -------
        ndarray of float32, shape (B, 1, 1)
            e⁻ per pixel per frame, b·f + dark ((1, 1, 1) for a scalar fraction); broadcasts
            against (B, P, P) frames.
        """
        f = np.asarray(fraction, dtype=np.float32).reshape(-1, 1, 1)
        return (np.float32(self.background_e_per_px) * f + np.float32(self.dark_e_per_px)).astype(np.float32)

    def expose(
        self,
        spots: np.ndarray,
        rng: np.random.Generator | None = None,
        noise: bool = True,
        fraction: np.ndarray | float = 1.0,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """Expose the detector: noiseless spots in, a detector frame out.

        Parameters
        ----------
        spots : ndarray of float32, shape (B, P, P)
            Noiseless spot images in photons (photo-electrons), B sub-apertures of P × P pixels.
        rng : numpy.random.Generator, optional
            Generator of every draw (required when ``noise`` and any noise is on).
        noise : bool, default True
            False → the expected image (calibration); no draw, no quantisation.
        fraction : float or ndarray, shape (B,), default 1.0
            Illuminated fraction f per sub-aperture (dimensionless).
        out : ndarray of float32, shape (B, P, P), optional
            Destination; a new array when None.

        Returns
        -------
        ndarray of float32, shape (B, P, P)
            The frame in e⁻ (``out`` when given), less the mean level if ``subtract_background``.

        Raises
        ------
        ValueError
            When noise is on and ``rng`` is None.
        """
        spots = np.asarray(spots, dtype=np.float32)
        if out is None:
            out = np.empty(spots.shape, dtype=np.float32)
        level = self.mean_level(fraction)
        np.add(spots, level, out=out)
        if noise:
            need_rng = self.photon_noise or self.read_noise_e > 0
            if need_rng and rng is None:
                raise ValueError("Detector.expose with noise needs a numpy Generator (rng)")
            if self.photon_noise:
                assert rng is not None  # refused above
                out[...] = rng.poisson(np.maximum(out, 0.0))
            if self.read_noise_e > 0:
                assert rng is not None
                out += np.float32(self.read_noise_e) * rng.standard_normal(out.shape, dtype=np.float32)
            if self.gain_e_per_adu is not None:
                g = np.float32(self.gain_e_per_adu)
                adu = np.rint(out / g) + np.float32(self.bias_adu)
                hi = np.inf if self.bits is None else float(2 ** int(self.bits) - 1)
                np.clip(adu, 0.0, hi, out=adu)
                np.multiply(adu - np.float32(self.bias_adu), g, out=out)
        if self.subtract_background:
            out -= level
        return out
