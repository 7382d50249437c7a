"""The GPU device's wavefront-sensing pipeline, written once for any NumPy-compatible array module.

From a pupil OPD to centroids, in float32, the same arithmetic as the software WFS
(``aosim.optics.shack_hartmann.ShackHartmann.spots``, ``aosim.optics.detector.Detector.expose``,
``aosim.optics.centroiding.Centroider``), with every sub-aperture in one batch:

1. (optional) bilinear oversampling of the OPD onto u × u samples per pupil pixel;
2. gather of each valid sub-aperture's p′ × p′ samples, field a = A·exp(i·2π·OPD/λ);
3. one batched, zero-padded 2-D FFT of size N = 2p′ per sub-aperture, intensity |E|²;
4. exact detector-pixel integration image = W · I · Wᵀ as two batched matrix products ("binning");
5. (optional) detector noise: Poisson on spot + background, Gaussian read noise, ADC quantisation;
6. centroiding (CoG, thresholded CoG or weighted CoG) by one (B, P²) @ (P², 3) product.

``xp`` is ``cupy`` on a GPU (the "gpu" device) or ``numpy`` (the "array-cpu" device: the same code
on the CPU, which is how this pipeline is tested on machines without a GPU). The tables that
define the sensor (gather indices, amplitudes, pixel-integration matrix, oversampling weights,
centroid weights) are computed on the host by :func:`tables_from_sensor` from the very
``ShackHartmann`` object the software WFS uses, and sent to the device in CONFIGURE.

Random numbers come from ``xp.random.RandomState(seed)``: noise is statistically identical to the
software WFS's but not the same draws (a GPU generator is not NumPy's).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib

import numpy as np

from aosim.optics.centroiding import moment_matrix

TABLE_ARRAYS = ("gather", "amplitude", "pixel_matrix_t", "moments", "fraction")
OPTIONAL_ARRAYS = ("os_lo", "os_hi", "os_w", "weights")


@functools.lru_cache(maxsize=1)
def gpu_available() -> tuple[bool, str]:
    """Say whether CuPy can run this pipeline on a CUDA device (probed once per process).

    The probe runs this pipeline's operations (FFT, GEMM, random draws, a copy back): the pip
    wheels also need the CUDA libraries.

    Returns
    -------
    ok : bool
        True when CuPy is installed and the probe ran on CUDA device 0.
    description : str
        The device description when ``ok``, else why not.
    """
    try:
        # by name: CuPy is the optional "gpu" extra, absent (and without type information) where mypy runs
        cupy = importlib.import_module("cupy")
    except Exception as exc:  # ImportError, or a broken CUDA install raising at import
        return False, f"CuPy is not importable ({type(exc).__name__}: {exc}); install aosim[gpu] on a GPU machine"
    try:
        n = cupy.cuda.runtime.getDeviceCount()
        if n < 1:
            return False, "CuPy sees no CUDA device"
        props = cupy.cuda.runtime.getDeviceProperties(0)
        name = props["name"].decode() if isinstance(props.get("name"), bytes) else str(props.get("name"))
        x = cupy.ones((2, 4, 4), dtype=cupy.complex64)
        probe = cupy.fft.fft2(x, s=(8, 8), axes=(1, 2)).real.reshape(16, 8) @ cupy.ones((8, 2), cupy.float32)
        probe = probe + cupy.random.RandomState(1).poisson(cupy.ones(4, cupy.float32)).sum()
        probe.get()
    except Exception as exc:  # no driver, missing cuFFT/cuBLAS/cuRAND/NVRTC, out of memory …
        return False, f"CuPy cannot run on the GPU ({type(exc).__name__}: {exc})"
    return True, f"{name} (CUDA device 0 of {n})"


def tables_from_sensor(sensor, detector=None) -> dict:
    """Return everything the device needs to reproduce ``sensor`` and ``detector``.

    Parameters
    ----------
    sensor : aosim.optics.shack_hartmann.ShackHartmann
        The software sensor whose geometry, image tables and centroider are copied.
    detector : aosim.optics.detector.Detector, optional
        The detector noise model (e⁻); None: noiseless.

    Returns
    -------
    dict
        Host NumPy arrays and plain scalars (msgpack-able with the protocol's array maps):
        geometry (n, u, B, p′, N, P), ``gather`` int32 (B, p′, p′) flat indices into the (n·u)²
        OPD grid, ``amplitude`` float32 (B, p′, p′), ``wavenumber`` 2π/λ (rad/m),
        ``pixel_matrix_t`` float32 (N, P) = Wᵀ, ``moments`` float32 (P², 3) = [1, x, y], the
        oversampling tables ``os_lo``/``os_hi`` int32 and ``os_w`` float32 (n·u,) when u > 1,
        the centroider (method, threshold, threshold_mode, ``weights`` float32 (B, P, P) for
        "wcog"), the illuminated ``fraction`` float32 (B,) and the detector model (e⁻, a dict,
        or None).
    """
    c = sensor.centroider
    img = sensor.image_tables()
    t = {
        "n": sensor.n,
        "u": sensor.phase_oversampling,
        "B": sensor.n_valid,
        "pu": sensor.p * sensor.phase_oversampling,
        "N": sensor.fft_size,
        "P": sensor.P,
        "wavenumber": img["wavenumber"],
        "gather": img["gather"].astype(np.int32),
        "amplitude": np.ascontiguousarray(img["amplitude"], np.float32),
        "pixel_matrix_t": np.ascontiguousarray(img["pixel_matrix_t"], np.float32),
        "moments": moment_matrix(sensor.P, np.float32),
        "fraction": np.asarray(sensor.illuminated_fraction, np.float32),
        "centroider": c.method,
        "threshold": c.threshold,
        "threshold_mode": c.threshold_mode,
    }
    if sensor.phase_oversampling > 1:
        t.update(
            os_lo=img["os_lo"].astype(np.int32),
            os_hi=img["os_hi"].astype(np.int32),
            os_w=np.asarray(img["os_w"], np.float32),
        )
    if c.method == "wcog":
        t["weights"] = np.ascontiguousarray(c.weights, np.float32)
    t["detector"] = None if detector is None else dataclasses.asdict(detector)
    return t


def _check_indices(name: str, idx, size: int) -> None:
    idx = np.asarray(idx)
    if idx.size and (idx.min() < 0 or idx.max() >= size):
        raise ValueError(f"tables: {name} indices span {idx.min()} … {idx.max()}, outside 0 … {size - 1}")


class PhasePipeline:
    """OPD → spot images → centroids on the array module ``xp`` (tables from :func:`tables_from_sensor`).

    ``frame(opd, flux, noise)`` returns (centroids float32 (B, 2) [cx, cy] pixels from the detector
    centre, images float32 (B, P, P) e⁻ or photons), both device arrays of ``xp``.

    Parameters
    ----------
    xp : module
        Array module: ``cupy`` (the "gpu" device) or ``numpy`` (the "array-cpu" device).
    tables : dict
        The sensor tables of :func:`tables_from_sensor` (host arrays; copied to ``xp``).
    seed : int, default 0
        Seed of the noise generator, 0 ≤ seed < 2**32.

    Raises
    ------
    ValueError
        The tables' shapes do not agree with their geometry, an index table is out of range, the
        centroider is unknown or the seed is out of range.
    """

    def __init__(self, xp, tables: dict, seed: int = 0):
        self.xp = xp
        f32 = xp.float32
        t = tables
        self.n, self.u, self.B, self.pu, self.N, self.P = (int(t[k]) for k in ("n", "u", "B", "pu", "N", "P"))
        B, pu, N, P = self.B, self.pu, self.N, self.P
        if tuple(np.shape(t["gather"])) != (B, pu, pu) or tuple(np.shape(t["pixel_matrix_t"])) != (N, P):
            raise ValueError(
                f"tables: gather {np.shape(t['gather'])} / pixel_matrix_t "
                f"{np.shape(t['pixel_matrix_t'])} do not match B={B}, p'={pu}, N={N}, P={P}"
            )
        if N < pu:
            raise ValueError(f"tables: FFT size N={N} is smaller than the sub-aperture's {pu} samples")
        # CuPy's take wraps out-of-range indices silently (NumPy raises): check them here, on the host
        nu = self.n * self.u
        _check_indices("gather", t["gather"], nu * nu)
        if self.u > 1:
            _check_indices("os_lo", t["os_lo"], self.n)
            _check_indices("os_hi", t["os_hi"], self.n)
        self.gather = xp.asarray(t["gather"], dtype=xp.int64)
        self.amp = xp.asarray(t["amplitude"], dtype=f32)
        self.k = np.float32(t["wavenumber"])
        self.WT = xp.asarray(t["pixel_matrix_t"], dtype=f32)
        self.M = xp.asarray(t["moments"], dtype=f32)
        self.fraction = xp.asarray(t["fraction"], dtype=f32).reshape(B, 1, 1)
        self.oversample = self.u > 1
        if self.oversample:
            self.os_lo = xp.asarray(t["os_lo"], dtype=xp.int64)
            self.os_hi = xp.asarray(t["os_hi"], dtype=xp.int64)
            self.os_w = xp.asarray(t["os_w"], dtype=f32)
        self.method = str(t["centroider"])
        if self.method not in ("cog", "tcog", "wcog"):
            raise ValueError(f"centroider {self.method!r}: expected cog, tcog or wcog")
        self.threshold = np.float32(t.get("threshold", 0.0))
        self.threshold_mode = str(t.get("threshold_mode", "relative"))
        self.weights = xp.asarray(t["weights"], dtype=f32) if self.method == "wcog" else None
        self.detector = t.get("detector")
        self.seed = int(seed)
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"seed {seed}: expected 0 ≤ seed < 2**32")
        # CuPy seeds element i with seed + i: seeds 2³² apart keep two sensors' streams from overlapping
        self.random = xp.random.RandomState(self.seed if xp is np else self.seed << 32)

    def _oversampled(self, opd):
        xp, w = self.xp, self.os_w
        a = xp.take(opd, self.os_lo, axis=1)
        b = xp.take(opd, self.os_hi, axis=1)
        a = a + (b - a) * w[None, :]
        out = xp.take(a, self.os_lo, axis=0)
        c = xp.take(a, self.os_hi, axis=0)
        return out + (c - out) * w[:, None]

    def spots(self, opd, flux: float):
        """Return the noiseless spot images of one OPD frame.

        Parameters
        ----------
        opd : ndarray of float32, shape (n, n)
            Pupil OPD in metres (host or ``xp`` array).
        flux : float
            Photons per frame collected by a fully illuminated sub-aperture.

        Returns
        -------
        ndarray of float32, shape (B, P, P)
            Spot images in photons (``xp`` array).
        """
        xp = self.xp
        B, N, P = self.B, self.N, self.P
        opd = xp.asarray(opd, dtype=xp.float32)
        if self.oversample:
            opd = self._oversampled(opd)
        ph = xp.take(opd.reshape(-1), self.gather) * self.k
        field = (xp.cos(ph) * self.amp).astype(xp.complex64)
        field += (xp.sin(ph) * self.amp) * np.complex64(1j)
        spec = xp.fft.fft2(field, s=(N, N), axes=(1, 2))  # zero-padded at the high end
        intensity = (spec.real * spec.real + spec.imag * spec.imag).astype(xp.float32, copy=False)
        u = xp.matmul(intensity.reshape(B * N, N), self.WT)  # (b, ny, jx): x integrated
        ut = xp.ascontiguousarray(u.reshape(B, N, P).transpose(0, 2, 1))
        v = xp.matmul(ut.reshape(B * P, N), self.WT)  # (b, jx, jy): y integrated
        img = xp.ascontiguousarray(v.reshape(B, P, P).transpose(0, 2, 1)) * np.float32(flux)
        return xp.maximum(img, np.float32(0.0))

    def expose(self, spots):
        """Return the detector frame: the model of aosim.optics.detector.Detector.expose.

        Parameters
        ----------
        spots : ndarray of float32, shape (B, P, P)
            Noiseless spot images, photons (``xp`` array).

        Returns
        -------
        ndarray of float32, shape (B, P, P)
            Detector frame in e⁻; ``spots`` itself when there is no detector model.
        """
        xp, d = self.xp, self.detector
        if d is None:
            return spots
        level = np.float32(d["background_e_per_px"]) * self.fraction + np.float32(d["dark_e_per_px"])
        out = spots + level
        if d["photon_noise"]:
            out = self.random.poisson(xp.maximum(out, 0.0)).astype(xp.float32)
        if d["read_noise_e"] > 0:
            out += np.float32(d["read_noise_e"]) * self.random.standard_normal(out.shape).astype(xp.float32)
        if d["gain_e_per_adu"] is not None:
            g = np.float32(d["gain_e_per_adu"])
            adu = xp.rint(out / g) + np.float32(d["bias_adu"])
            hi = np.inf if d["bits"] is None else float(2 ** int(d["bits"]) - 1)
            adu = xp.clip(adu, 0.0, hi)
            out = ((adu - np.float32(d["bias_adu"])) * g).astype(xp.float32)
        if d["subtract_background"]:
            out -= level
        return out

    def centroids(self, images):
        """Return the centroids: the model of aosim.optics.centroiding.Centroider.

        Parameters
        ----------
        images : ndarray of float32, shape (B, P, P)
            Spot images or detector frames (``xp`` array).

        Returns
        -------
        ndarray of float32, shape (B, 2)
            Centroids [cx, cy] in pixels from the detector centre; 0 where a spot's sum is ≤ 0.
        """
        xp = self.xp
        B, P = self.B, self.P
        if self.method == "tcog":
            if self.threshold_mode == "relative":
                t = images.max(axis=(1, 2), keepdims=True) * self.threshold
            else:
                t = self.threshold
            src = xp.maximum(images - t, np.float32(0.0))
        elif self.method == "wcog":
            src = images * self.weights
        else:
            src = images
        sums = xp.matmul(src.reshape(B, P * P), self.M)
        s0 = sums[:, 0:1]
        ok = s0 > 0
        return xp.where(ok, sums[:, 1:3] / xp.where(ok, s0, np.float32(1.0)), np.float32(0.0)).astype(xp.float32)

    def frame(self, opd, flux: float, noise: bool):
        """Return the centroids and images of one OPD frame.

        Parameters
        ----------
        opd : ndarray of float32, shape (n, n)
            Pupil OPD in metres.
        flux : float
            Photons per frame collected by a fully illuminated sub-aperture.
        noise : bool
            Apply the detector model (False: the noiseless spots, as the software WFS during
            calibration).

        Returns
        -------
        centroids : ndarray of float32, shape (B, 2)
            Centroids [cx, cy] in pixels from the detector centre (``xp`` array).
        images : ndarray of float32, shape (B, P, P)
            The centroided images, e⁻ (photons when ``noise`` is False) (``xp`` array).
        """
        images = self.spots(opd, flux)
        if noise:
            images = self.expose(images)
        return self.centroids(images), images
