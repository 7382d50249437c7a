"""The emulated device's fixed-point centroiding pipeline, bit-exact to PROTOCOL.md §4.

Everything here is integer arithmetic (numpy int64 where the widths provably fit, Python ints
otherwise) except the single float64 multiply of the pixel quantiser (input pixels arrive as
float32 photons/e⁻; a real device receives ADC words and skips that multiply).
"""

from __future__ import annotations

import dataclasses

import numpy as np

# status flags (PROTOCOL.md §3, SLOPES.flags)
PIX_SAT = 1  # a pixel hit 2^pixel_bits − 1
PIX_NEG = 2  # a negative input pixel was clipped to 0
ACC_SAT = 4  # an accumulator saturated
OUT_SAT = 8  # a centroid or slope word saturated to out_bits
ZERO_FLUX = 16  # a spot's Σ I was 0 (its centroid is 0)
FLAG_NAMES = {PIX_SAT: "PIX_SAT", PIX_NEG: "PIX_NEG", ACC_SAT: "ACC_SAT", OUT_SAT: "OUT_SAT", ZERO_FLUX: "ZERO_FLUX"}

MAX_PIXEL_BITS, MAX_ACC_BITS, MAX_OUT_BITS, MAX_FRAC_BITS, MAX_P = 32, 62, 32, 24, 64


@dataclasses.dataclass
class Design:
    """The fixed-point design a CONFIGURE message carries (PROTOCOL.md §4).

    Parameters
    ----------
    n_valid : int
        Number B of valid sub-apertures (spots per frame).
    P : int
        Detector pixels per sub-aperture side (2 … ``MAX_P``).
    pixel_bits : int, default 16
        Unsigned pixel word width (1 … ``MAX_PIXEL_BITS``).
    pixel_gain : float, default 1.0
        Quantiser gain, LSB per photon (e⁻) of the input images; finite, > 0.
    acc_bits : int, default 48
        Accumulator width (Σ I unsigned, Σ x·I signed; 2 … ``MAX_ACC_BITS``).
    frac_bits : int, default 10
        Fractional bits f of the centroid output: one LSB is 2^−f pixel (0 … ``MAX_FRAC_BITS``).
    out_bits : int, default 24
        Signed centroid and slope word width (2 … ``MAX_OUT_BITS``).
    centroider : str, default "cog"
        "cog" or "tcog".
    threshold_q16 : int, default 0
        tcog: threshold as a fraction of the spot maximum, unsigned Q0.16 (0 … 65535).
    reference_q : ndarray of int64, shape (2·n_valid,), optional
        Reference centroids [rx…, ry…] in Q(frac_bits) pixels; None: zeros (set by :meth:`check`).
    """

    n_valid: int
    P: int
    pixel_bits: int = 16
    pixel_gain: float = 1.0  # LSB per photon (e⁻) of the input images
    acc_bits: int = 48
    frac_bits: int = 10
    out_bits: int = 24
    centroider: str = "cog"  # "cog" or "tcog"
    threshold_q16: int = 0  # tcog: threshold fraction of the spot maximum, unsigned Q0.16
    reference_q: np.ndarray | None = None  # int (2·n_valid,) [rx…, ry…] in Q(frac_bits) pixels

    def check(self) -> None:
        """Validate every field against the device's limits; fill and normalise ``reference_q``.

        Raises
        ------
        ValueError
            A field is outside the range the device supports (the message names it).
        """
        if not (1 <= self.pixel_bits <= MAX_PIXEL_BITS):
            raise ValueError(f"pixel_bits {self.pixel_bits} outside 1…{MAX_PIXEL_BITS}")
        if not (2 <= self.P <= MAX_P) or self.n_valid < 1:
            raise ValueError(f"geometry n_valid={self.n_valid}, P={self.P} unsupported (P ≤ {MAX_P})")
        if not (2 <= self.acc_bits <= MAX_ACC_BITS):
            raise ValueError(f"acc_bits {self.acc_bits} outside 2…{MAX_ACC_BITS}")
        if not (0 <= self.frac_bits <= MAX_FRAC_BITS):
            raise ValueError(f"frac_bits {self.frac_bits} outside 0…{MAX_FRAC_BITS}")
        if not (2 <= self.out_bits <= MAX_OUT_BITS):
            raise ValueError(f"out_bits {self.out_bits} outside 2…{MAX_OUT_BITS}")
        if self.centroider not in ("cog", "tcog"):
            raise ValueError(f"centroider {self.centroider!r} not implemented by the device (cog, tcog)")
        if not (0 <= self.threshold_q16 < 1 << 16):
            raise ValueError("threshold_q16 outside 0…65535")
        if not (self.pixel_gain > 0 and np.isfinite(self.pixel_gain)):
            raise ValueError("pixel_gain must be finite and > 0")
        if self.reference_q is None:
            self.reference_q = np.zeros(2 * self.n_valid, np.int64)
        self.reference_q = np.asarray(self.reference_q, dtype=np.int64).reshape(-1)
        if self.reference_q.shape != (2 * self.n_valid,):
            raise ValueError(f"reference table must have 2·n_valid = {2 * self.n_valid} entries")


def round_half_up(v: np.ndarray) -> np.ndarray:
    """Round half up, floor(v + 1/2) (not NumPy's round half to even).

    Parameters
    ----------
    v : ndarray of float
        Values of any shape.

    Returns
    -------
    ndarray of float
        Rounded values, same shape and dtype.
    """
    return np.floor(v + 0.5)


def quantise(images: np.ndarray, d: Design) -> tuple[np.ndarray, int]:
    """Quantise the pixels (§4.1): q = clip(floor(I·g + 1/2), 0, 2^pixel_bits − 1).

    Parameters
    ----------
    images : ndarray of float32, shape (B, P, P)
        Spot images, photons (e⁻).
    d : Design
        The fixed-point design (``pixel_gain`` g, ``pixel_bits``).

    Returns
    -------
    q : ndarray of int64, shape (B, P, P)
        Pixel words.
    flags : int
        ``PIX_NEG`` if an input pixel was negative, ``PIX_SAT`` if a word hit full scale.
    """
    v = np.asarray(images, dtype=np.float32).astype(np.float64) * float(d.pixel_gain)
    top = (1 << d.pixel_bits) - 1
    flags = 0
    if np.any(v < 0):
        flags |= PIX_NEG
    q = round_half_up(v)
    np.clip(q, 0, top, out=q)
    q = q.astype(np.int64)
    if np.any(q == top):
        flags |= PIX_SAT
    return q, flags


def threshold(q: np.ndarray, d: Design) -> np.ndarray:
    """Subtract the tcog threshold (§4.2): t_b = (max_b · thr + 2^15) >> 16, q' = max(q − t_b, 0).

    Parameters
    ----------
    q : ndarray of int64, shape (B, P, P)
        Pixel words.
    d : Design
        The design; only "tcog" thresholds (``threshold_q16`` = thr).

    Returns
    -------
    ndarray of int64, shape (B, P, P)
        Thresholded words; ``q`` itself for "cog".
    """
    if d.centroider != "tcog":
        return q
    mx = q.reshape(q.shape[0], -1).max(axis=1)
    t = (mx * d.threshold_q16 + (1 << 15)) >> 16
    return np.maximum(q - t[:, None, None], 0)


def half_pixel_coords(P: int) -> np.ndarray:
    """Return x_h = 2k − (P − 1), k = 0 … P−1: pixel centres from the spot centre in half pixels.

    Parameters
    ----------
    P : int
        Pixels per sub-aperture side.

    Returns
    -------
    ndarray of int64, shape (P,)
        Pixel-centre coordinates in half pixels.
    """
    return 2 * np.arange(P, dtype=np.int64) - (P - 1)


def accumulate(q: np.ndarray, d: Design) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Accumulate the moments (§4.3): S0 = Σ q, Sx = Σ x_h q, Sy = Σ y_h q, saturated to acc_bits.

    Parameters
    ----------
    q : ndarray of int64, shape (B, P, P)
        Pixel words (row = y, column = x).
    d : Design
        The design (``P``, ``acc_bits``).

    Returns
    -------
    s0 : ndarray of int64, shape (B,)
        Σ q, saturated to unsigned acc_bits.
    sx, sy : ndarray of int64, shape (B,)
        Σ x_h q and Σ y_h q (half pixels × LSB), saturated to signed acc_bits.
    flags : int
        ``ACC_SAT`` if any sum saturated.
    """
    xh = half_pixel_coords(d.P)
    s0 = q.sum(axis=(1, 2))
    sx = (q.sum(axis=1) * xh[None, :]).sum(axis=1)
    sy = (q.sum(axis=2) * xh[None, :]).sum(axis=1)
    u_top = (1 << d.acc_bits) - 1
    s_lo, s_hi = -(1 << (d.acc_bits - 1)), (1 << (d.acc_bits - 1)) - 1
    flags = 0
    if np.any(s0 > u_top) or np.any(sx < s_lo) or np.any(sx > s_hi) or np.any(sy < s_lo) or np.any(sy > s_hi):
        flags |= ACC_SAT
    return np.minimum(s0, u_top), np.clip(sx, s_lo, s_hi), np.clip(sy, s_lo, s_hi), flags


def divide(s: np.ndarray, s0: np.ndarray, d: Design) -> tuple[np.ndarray, int]:
    """Divide (§4.4): c = floor((S·2^f + S0) / (2·S0)) = round-half-up(S/(2·S0)·2^f).

    c = 0 where S0 = 0; saturated to signed out_bits.

    Parameters
    ----------
    s : ndarray of int64, shape (B,)
        First moment Sx or Sy, half pixels × LSB.
    s0 : ndarray of int64, shape (B,)
        Zeroth moment S0.
    d : Design
        The design (f = ``frac_bits``, ``acc_bits``, ``out_bits``).

    Returns
    -------
    c : ndarray of int64, shape (B,)
        Centroids in Q(frac_bits) pixels.
    flags : int
        ``ZERO_FLUX`` if some S0 = 0, ``OUT_SAT`` if a centroid saturated.
    """
    flags = ZERO_FLUX if np.any(s0 == 0) else 0
    safe = np.where(s0 == 0, 1, s0)
    if d.acc_bits + d.frac_bits + 2 <= 62:
        c = (s * (1 << d.frac_bits) + safe) // (2 * safe)
    else:  # exact in Python integers
        so, s0o = s.astype(object), safe.astype(object)
        c = np.array((so * (1 << d.frac_bits) + s0o) // (2 * s0o), dtype=object)
    c = np.where(s0 == 0, 0, c)
    c, f2 = saturate(c, d.out_bits)
    return c, flags | f2


def saturate(c: np.ndarray, bits: int) -> tuple[np.ndarray, int]:
    """Clip to a signed word of ``bits`` bits.

    Parameters
    ----------
    c : ndarray of int
        Values of any shape (int64 or Python-int object array).
    bits : int
        Signed word width.

    Returns
    -------
    c : ndarray of int64
        Values clipped to −2^(bits−1) … 2^(bits−1) − 1, same shape.
    flags : int
        ``OUT_SAT`` if any value was clipped, else 0.
    """
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    flags = OUT_SAT if (np.any(c < lo) or np.any(c > hi)) else 0
    return np.clip(np.asarray(c), lo, hi).astype(np.int64), flags


def pipeline(images: np.ndarray, d: Design) -> tuple[np.ndarray, int, dict]:
    """Run the whole fixed-point pipeline on one frame: images in, slope words out.

    Parameters
    ----------
    images : ndarray of float32, shape (B, P, P)
        Spot images, photons (e⁻).
    d : Design
        The checked design (:meth:`Design.check` has filled ``reference_q``).

    Returns
    -------
    words : ndarray of int64, shape (2B,)
        Slope words [dx…, dy…] in Q(frac_bits) pixels: centroid − reference, saturated to out_bits.
    flags : int
        OR of the status flags of every stage.
    diagnostics : dict
        Per-frame diagnostics ``sum_min``, ``sum_max`` (smallest and largest S0, LSB).
    """
    q, flags = quantise(images, d)
    q = threshold(q, d)
    s0, sx, sy, f = accumulate(q, d)
    flags |= f
    cx, f1 = divide(sx, s0, d)
    cy, f2 = divide(sy, s0, d)
    flags |= f1 | f2
    c = np.concatenate([cx, cy])
    out, f3 = saturate(c - d.reference_q, d.out_bits)
    return out, flags | f3, {"sum_min": int(s0.min()), "sum_max": int(s0.max())}


def flag_names(flags: int) -> list[str]:
    """Name the status flags set in ``flags``.

    Parameters
    ----------
    flags : int
        OR of status flags.

    Returns
    -------
    list of str
        Names of the set flags ("PIX_SAT", …), in bit order.
    """
    return [n for b, n in FLAG_NAMES.items() if flags & b]


def pixel_bound_px(images: np.ndarray, d: Design, centroids_px: np.ndarray) -> np.ndarray:
    """Return the per-spot pixel-quantisation term of the error bound (PROTOCOL.md §5), in pixels.

    ½ · Σ_i |x_i − c| / Σ q for cx, and the same in y; valid for cog with non-negative,
    unsaturated pixels.

    Parameters
    ----------
    images : ndarray of float32, shape (B, P, P)
        Spot images, photons (e⁻).
    d : Design
        The fixed-point design.
    centroids_px : ndarray of float, shape (B, 2)
        The float centroids [cx, cy] in pixels.

    Returns
    -------
    ndarray of float64, shape (2B,)
        The bound [x…, y…] in pixels.
    """
    q, _ = quantise(images, d)
    s0 = np.maximum(q.sum(axis=(1, 2)), 1).astype(np.float64)
    x = np.arange(d.P) - (d.P - 1) / 2.0
    bx = (np.abs(x[None, :] - centroids_px[:, 0:1]).sum(axis=1) * d.P) / (2 * s0)
    by = (np.abs(x[None, :] - centroids_px[:, 1:2]).sum(axis=1) * d.P) / (2 * s0)
    return np.concatenate([bx, by])


def design_for_sensor(
    sensor,
    pixel_bits: int = 16,
    frac_bits: int = 10,
    acc_bits: int = 48,
    out_bits: int = 24,
    flux: float = 1.0,
    pixel_gain: float = 0.0,
    centroider: str = "cog",
    threshold: float = 0.0,
) -> dict:
    """Return the CONFIGURE fields for a ShackHartmann ``sensor`` (PROTOCOL.md §4).

    Parameters
    ----------
    sensor : aosim.optics.shack_hartmann.ShackHartmann
        The sensor (geometry, pixel scale, reference slopes).
    pixel_bits : int, default 16
        Unsigned pixel word width.
    frac_bits : int, default 10
        Fractional bits of the centroid output.
    acc_bits : int, default 48
        Accumulator width.
    out_bits : int, default 24
        Signed centroid and slope word width.
    flux : float, default 1.0
        Photons per frame collected by a full sub-aperture, mapped to full scale when
        ``pixel_gain`` is 0.
    pixel_gain : float, default 0.0
        Quantiser gain in LSB per photon (e⁻); 0: (2^pixel_bits − 1) / ``flux``.
    centroider : str, default "cog"
        "cog" or "tcog".
    threshold : float, default 0.0
        tcog: threshold as a fraction of each spot's maximum (sent as Q0.16).

    Returns
    -------
    dict
        Geometry (``n_valid``, ``P``, ``pixel_scale_rad`` in rad/pixel), word widths, the pixel
        gain, the centroider and ``reference_q`` (int64 (2·n_valid,)): the reference centroids
        rounded to Q(frac_bits) pixels.
    """
    s = sensor.pixel_scale_rad
    gain = pixel_gain or ((1 << pixel_bits) - 1) / max(flux, 1e-30)
    ref_px = sensor.reference.astype(np.float64) / s
    return dict(
        n_valid=sensor.n_valid,
        P=sensor.P,
        pixel_scale_rad=float(s),
        pixel_bits=pixel_bits,
        pixel_gain=float(gain),
        acc_bits=acc_bits,
        frac_bits=frac_bits,
        out_bits=out_bits,
        centroider=centroider,
        threshold_q16=int(np.floor(threshold * 65536 + 0.5)) if centroider == "tcog" else 0,
        reference_q=np.floor(ref_px * 2.0**frac_bits + 0.5).astype(np.int64),
    )
