"""Telescope pupil masks (geometry only: no I/O, no random draws).

Conventions: square grid of ``n_px`` × ``n_px`` pixels, row index = y, column index = x,
pupil pixel scale ``diameter_m / n_px`` (m/pixel), pixel-centre sampling: pixel (i, j) samples
the point x = (j − (n_px−1)/2)·dx, y = (i − (n_px−1)/2)·dx, so the pupil centre lies at pixel
coordinate ((n_px−1)/2, (n_px−1)/2). The mask is binary (0 or 1), float32.
"""

from __future__ import annotations

import numpy as np


def pupil_coordinates(n_px: int, pixel_scale_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Return pixel-centre coordinates (x, y) in metres, origin at the centre.

    Parameters
    ----------
    n_px : int
        Pixels across the square grid.
    pixel_scale_m : float
        Pixel side (m).

    Returns
    -------
    x : ndarray of float64, shape (n_px, n_px)
        x coordinate of each pixel centre (m), varying along columns.
    y : ndarray of float64, shape (n_px, n_px)
        y coordinate of each pixel centre (m), varying along rows.
    """
    c = (np.arange(n_px, dtype=np.float64) - (n_px - 1) / 2.0) * pixel_scale_m
    y, x = np.meshgrid(c, c, indexing="ij")
    return x, y


def make_pupil(
    n_px: int,
    diameter_m: float,
    obstruction_ratio: float = 0.0,
    n_spiders: int = 0,
    spider_width_m: float = 0.0,
    spider_angle_deg: float = 0.0,
) -> np.ndarray:
    """Make a binary telescope pupil, 1 inside the clear aperture, 0 elsewhere.

    Parameters
    ----------
    n_px : int
        Pixels across the grid; the pupil pixel scale is ``diameter_m / n_px`` (m).
    diameter_m : float
        Outer diameter D (m); a pixel is clear if its centre lies at radius ≤ D/2.
    obstruction_ratio : float, default 0.0
        Central obstruction diameter / D (dimensionless, 0 ≤ ε < 1); a pixel is blocked if its
        centre lies at radius < ε·D/2.
    n_spiders : int, default 0
        Number of spider arms, each a half-line from the centre; arm k points at angle
        ``spider_angle_deg + k·360/n_spiders`` (degrees, counter-clockwise from +x). Four arms at
        0° make a "+" cross of two full-diameter bars.
    spider_width_m : float, default 0.0
        Full width of each arm (m); a pixel centre closer than half of it to an arm is blocked.
    spider_angle_deg : float, default 0.0
        Angle of the first arm (degrees).

    Returns
    -------
    ndarray of float32, shape (n_px, n_px)
        The mask, 0 or 1.

    Raises
    ------
    ValueError
        For ``n_px`` < 1, ``diameter_m`` <= 0, ``obstruction_ratio`` outside [0, 1), or a negative
        spider count or width.
    """
    n_px = int(n_px)
    if n_px < 1:
        raise ValueError(f"n_px must be ≥ 1, got {n_px}")
    if not diameter_m > 0:
        raise ValueError(f"diameter_m must be > 0, got {diameter_m}")
    if not 0.0 <= obstruction_ratio < 1.0:
        raise ValueError(f"obstruction_ratio must be in [0, 1), got {obstruction_ratio}")
    if n_spiders < 0 or spider_width_m < 0:
        raise ValueError("n_spiders and spider_width_m must be ≥ 0")
    dx = diameter_m / n_px
    x, y = pupil_coordinates(n_px, dx)
    r = np.hypot(x, y)
    clear = r <= diameter_m / 2.0
    if obstruction_ratio > 0:
        clear &= r >= obstruction_ratio * diameter_m / 2.0
    if n_spiders > 0 and spider_width_m > 0:
        for k in range(int(n_spiders)):
            a = np.deg2rad(spider_angle_deg + 360.0 * k / n_spiders)
            along = x * np.cos(a) + y * np.sin(a)
            across = -x * np.sin(a) + y * np.cos(a)
            clear &= ~((along >= 0) & (np.abs(across) <= spider_width_m / 2.0))
    return clear.astype(np.float32)
