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
    """The fixed-point design a CONFIGURE message carries."""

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
    return np.floor(v + 0.5)


def quantise(images: np.ndarray, d: Design) -> tuple[np.ndarray, int]:
    """§4.1: q = clip(floor(I·g + 1/2), 0, 2^pixel_bits − 1) as int64 (B, P, P); flags."""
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
    """§4.2 (tcog): t_b = (max_b · thr + 2^15) >> 16, q' = max(q − t_b, 0)."""
    if d.centroider != "tcog":
        return q
    mx = q.reshape(q.shape[0], -1).max(axis=1)
    t = (mx * d.threshold_q16 + (1 << 15)) >> 16
    return np.maximum(q - t[:, None, None], 0)


def half_pixel_coords(P: int) -> np.ndarray:
    """x_h = 2k − (P − 1), k = 0 … P−1: pixel centres from the spot centre in half pixels (int64)."""
    return 2 * np.arange(P, dtype=np.int64) - (P - 1)


def accumulate(q: np.ndarray, d: Design) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """§4.3: S0 = Σ q, Sx = Σ x_h q, Sy = Σ y_h q, exact then saturated to acc_bits."""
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
    """§4.4: c = floor((S·2^f + S0) / (2·S0)) = round-half-up(S/(2·S0)·2^f), c = 0 where S0 = 0;
    saturated to signed out_bits."""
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
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    flags = OUT_SAT if (np.any(c < lo) or np.any(c > hi)) else 0
    return np.clip(np.asarray(c), lo, hi).astype(np.int64), flags


def pipeline(images: np.ndarray, d: Design) -> tuple[np.ndarray, int, dict]:
    """Images (B, P, P) float32 → slope words int64 (2B,) [dx…, dy…] in Q(frac_bits) pixels
    (centroid − reference, saturated to out_bits), flags, per-frame diagnostics."""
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
    return [n for b, n in FLAG_NAMES.items() if flags & b]


def pixel_bound_px(images: np.ndarray, d: Design, centroids_px: np.ndarray) -> np.ndarray:
    """Per-spot pixel-quantisation term of the bound (PROTOCOL.md §5), pixels, (B,):
    ½ · Σ_i |x_i − c| / Σ q (for cx) and the same in y, as (2B,) [x…, y…]; valid for cog with
    non-negative, unsaturated pixels. ``centroids_px`` (B, 2) are the float centroids."""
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
    """CONFIGURE fields for a ShackHartmann ``sensor``: geometry, word widths, the pixel gain that maps
    ``flux`` photons (a full sub-aperture) to full scale unless ``pixel_gain`` is given, and the
    reference centroids rounded to Q(frac_bits) pixels (PROTOCOL.md §4)."""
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
