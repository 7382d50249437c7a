"""Science camera service: PSFs of one or more targets through every layer (atmosphere, DMs).

For each target at field position θ: path OPD = Σ layers (shift h·θ, bilinear sub-pixel), pupil,
PSF by zero-padded FFT (Nyquist at the target wavelength by default); long exposure accumulated from
iteration ``exposure_start`` on. ``finish`` writes ``science_<target>.fits`` and returns the
``science`` section of summary.json (``strehl``: the long exposure at the optical axis over the
diffraction PSF there, unbiased for any exposure length; ``strehl_peak``: its largest pixel, the
``strehl`` of earlier versions, biased high for finite exposures; ``strehl_phase`` from the residual phase variance;
FWHM, EE50/EE80 radii, residual OPD rms piston-removed and tip-tilt-removed: ``residual_rms_nm``,
``residual_tt_removed_rms_nm``, FITS cards RESRMS and RESTTRMS).

Sharding (manifest ``shards = N``): by targets, contiguous groups of about equal size; each member
images, writes and summarises its own targets, and the gather stacks their PSFs and Strehls back in
target order (every target's PSF is computed alone, so the bits do not change).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from aosim.errors import ParamError
from aosim.optics.propagation import check_footprint, prefer_kernels_for, stack_of, sum_stacks_many
from aosim.optics.pupil import make_pupil
from aosim.optics.units import ARCSEC
from aosim.ports import ImageMeta, StrehlMeta
from aosim.compose.params import param
from aosim.stage import In, InputFrame, Out, Output, PortSpec, Stage

# relative: installed as aosim.services.science, checked by mypy as services.science (no aosim/services folder)
from . import metrics
from .fits_output import write_psf_fits
from .imaging import BLOCKED_FFT_ABOVE, PSFBatch, PSFImager


@dataclasses.dataclass
class TargetParams:
    """One science target (an entry of the manifest key ``targets``).

    Parameters
    ----------
    name : str
        Target name: letters, digits, '-' or '_' (FITS file science_<name>.fits).
    wavelength_m : float
        Imaging wavelength in metres (> 0).
    position_arcsec : list of float, default [0.0, 0.0]
        [x, y] field position in arcsec (two values).
    """

    name: str = param(doc="target name (FITS file science_<name>.fits)")
    wavelength_m: float = param(units="m", gt=0.0)
    position_arcsec: list[float] = param(
        default_factory=lambda: [0.0, 0.0], units="arcsec", min_len=2, max_len=2, doc="[x, y] field position"
    )


@dataclasses.dataclass
class ScienceParams:
    """Parameters of the science camera service (manifest keys).

    Parameters
    ----------
    telescope_diameter_m : float
        Telescope diameter in metres (> 0).
    pupil_pixels : int
        Pupil sampling in pixels across (> 1).
    obstruction_ratio : float, default 0.0
        Central obstruction diameter / D (dimensionless, in [0, 1)).
    n_spiders : int, default 0
        Number of spider arms (0 to 16).
    spider_width_m : float, default 0.0
        Full width of each spider arm in metres (≥ 0).
    spider_angle_deg : float, default 0.0
        Angle of the first spider arm in degrees.
    targets : list of TargetParams
        The targets imaged (1 to 256, unique names).
    samples_per_lambda_over_d : float, default 2.0
        PSF pixels per λ/D (2 = Nyquist, > 0.5).
    fft_size : int, default 0
        FFT size N in pixels (≥ the pupil); 0: samples_per_lambda_over_d × pupil_pixels.
    exposure_start : int, default 0
        Loop iterations left out of the long exposure (after any calibration).
    metrics_every : int, default 1
        Instantaneous Strehl and residual variance every this many loop iterations (≥ 1; the PSF
        is accumulated every iteration).
    shape_metrics : bool, default True
        FWHM and EE radii of the long exposure at the end (at 8192² they take minutes and
        several GB: off for the ELT manifest).
    """

    telescope_diameter_m: float = param(units="m", gt=0.0)
    pupil_pixels: int = param(units="px", gt=1)
    obstruction_ratio: float = param(0.0, units="", ge=0.0, lt=1.0, doc="central obstruction diameter / D")
    n_spiders: int = param(0, units="", ge=0, le=16)
    spider_width_m: float = param(0.0, units="m", ge=0.0)
    spider_angle_deg: float = param(0.0, units="deg")
    targets: list[TargetParams] = param(default_factory=list, min_len=1, max_len=256)
    samples_per_lambda_over_d: float = param(2.0, units="px per λ/D", gt=0.5, doc="2 = Nyquist")
    fft_size: int = param(0, units="px", ge=0, doc="0: samples_per_lambda_over_d × pupil_pixels")
    exposure_start: int = param(
        0, units="iterations", ge=0, doc="loop iterations left out of the long exposure (after any calibration)"
    )
    metrics_every: int = param(
        1,
        units="iterations",
        ge=1,
        doc="instantaneous Strehl and residual variance every this many loop iterations "
        "(the PSF is accumulated every iteration)",
    )
    shape_metrics: bool = param(
        True,
        doc="FWHM and EE radii of the long exposure at the end (at 8192² "
        "they take minutes and several GB: off for the ELT manifest)",
    )

    def validate(self):
        """Check the target names, which the field constraints cannot express.

        Raises
        ------
        ParamError
            If two targets share a name, or a name has characters other than letters, digits,
            '-' or '_'.
        """
        names = [t.name for t in self.targets]
        if len(set(names)) != len(names):
            raise ParamError(f"targets: names must be unique, got {names}")
        for t in self.targets:
            if not t.name.replace("_", "").replace("-", "").isalnum():
                raise ParamError(f"targets: name {t.name!r} must be letters, digits, '-' or '_'")

    def fft_pixels(self) -> int:
        """Return the FFT size N of every target's PSF.

        Returns
        -------
        int
            ``fft_size``, or round(samples_per_lambda_over_d × pupil_pixels) if it is 0 (pixels;
            the PSFs are (N, N)).
        """
        return self.fft_size or int(round(self.samples_per_lambda_over_d * self.pupil_pixels))


def _targets_of(params: ScienceParams, shard) -> ScienceParams:
    """Return the parameters of one shard: contiguous targets, as equal in number as they divide."""
    T, n, i = len(params.targets), shard.count, shard.index
    return dataclasses.replace(params, targets=params.targets[i * T // n : (i + 1) * T // n])


class ScienceCamera(Stage):
    """Imaging of point sources through all layers; long-exposure PSF metrics per target.

    Parameters
    ----------
    name : str
        The service's name in the manifest.
    params : ScienceParams
        The service's parameters.
    run : RunInfo
        Run-wide settings (calibration iterations: the loop index j = k − C).
    """

    inputs = {
        "layers": In(
            many=True,
            default=("atmos.layers",),
            doc="layer stacks (atmosphere, DM surfaces), summed along each line of sight",
        )
    }
    outputs = {
        "psf": Out(units="", doc="(T, N, N) instantaneous PSFs, each of sum 1"),
        "strehl": Out(units="", doc="(T,) instantaneous Strehl (PSF peak)"),
    }
    Params = ScienceParams

    @classmethod
    def output_specs(cls, params, run, input_specs):
        pixel = params.telescope_diameter_m / params.pupil_pixels
        for t in params.targets:
            check_footprint(
                input_specs.get("layers"), t.position_arcsec, params.pupil_pixels, pixel, f"target {t.name}"
            )
        N = params.fft_pixels()
        if N < params.pupil_pixels:
            raise ParamError(f"fft_size {N} is smaller than the pupil ({params.pupil_pixels} px)")
        T = len(params.targets)
        names = tuple(t.name for t in params.targets)
        return {
            "psf": PortSpec((T, N, N), "float32", "", ImageMeta("psf", names).to_meta()),
            "strehl": PortSpec((T,), "float32", "", StrehlMeta(names).to_meta()),
        }

    # -- sharding by targets (manifest shards = N): each member images its own targets ---------
    @classmethod
    def shard_parts(cls, params):
        return len(params.targets)

    @classmethod
    def shard_output_specs(cls, params, run, input_specs, shard):
        cls.output_specs(params, run, input_specs)  # every footprint checked as for the whole
        return cls.output_specs(_targets_of(params, shard), run, {})

    @classmethod
    def gather(cls, params, port, parts):
        return np.concatenate([f.array for f in parts])  # (T, N, N) PSFs and (T,) Strehls, target order

    def setup(self, ctx):
        prefer_kernels_for(self.run.iterations)  # compiled layer reads for a long run
        if self.shard is not None:  # this member's targets only: its PSFs, FITS files and summary entries
            self.params = _targets_of(self.params, self.shard)
        p = self.params
        self.out_dir = Path(ctx.out_dir)
        self.pixel_m = p.telescope_diameter_m / p.pupil_pixels
        self.pupil = make_pupil(
            p.pupil_pixels,
            p.telescope_diameter_m,
            p.obstruction_ratio,
            p.n_spiders,
            p.spider_width_m,
            p.spider_angle_deg,
        )
        N = p.fft_pixels()
        self.imagers = [PSFImager(self.pupil, self.pixel_m, t.wavelength_m, fft_size=N) for t in p.targets]
        self.directions = [np.array(t.position_arcsec, dtype=float) * ARCSEC for t in p.targets]
        # one FFT plan and (T, n, n) passes for all targets (the blocked transform of a huge N: one by one)
        self.batch = PSFBatch(self.imagers) if N <= BLOCKED_FFT_ABOVE else None
        self.peaks = np.array([im.diffraction_peak for im in self.imagers], dtype=np.float32)  # as psf.max() / peak
        self.wavelengths = [im.wavelength_m for im in self.imagers]
        self.rad2_to_m2 = np.array([(wl / (2 * np.pi)) ** 2 for wl in self.wavelengths])  # phase → OPD variance
        T = len(p.targets)
        # every target's path OPD (m) of the current step, made in one call: the ground layer and a
        # ground-conjugate DM are the same for every direction and are interpolated once
        self.opds = np.zeros((T, p.pupil_pixels, p.pupil_pixels), dtype=np.float32)
        self.residuals = metrics.ResidualVariances(self.pupil)  # piston- and tip-tilt-removed, all targets
        self.psf = np.zeros((T, N, N), dtype=np.float32)
        self.strehl = np.zeros(T, dtype=np.float32)
        self.long_exposure = np.zeros((T, N, N), dtype=np.float64)
        self.variance_sum = np.zeros(T)  # Σ residual phase variance (rad²) over the exposure
        self.opd_variance_sum = np.zeros(T)  # Σ residual OPD variance (m²)
        self.opd_tt_variance_sum = np.zeros(T)  # Σ tip-tilt-removed residual OPD variance (m²)
        self.frames = 0
        self.measured_frames = 0  # frames of the exposure whose residual variance was measured
        self.iterations = 0
        # instantaneous Strehl per loop iteration: one float32 row per iteration in an array that
        # doubles when full (a list of small arrays would cost ~100 bytes per iteration on long runs)
        self.strehl_series = np.zeros((1024, T), dtype=np.float32)
        self.n_series = 0

    def _paths(self, layers) -> np.ndarray:
        return sum_stacks_many(
            [stack_of(f) for f in layers], self.pixel_m, self.directions, self.params.pupil_pixels, self.opds
        )

    def step(self, k: int, layers: list[InputFrame]) -> dict[str, np.ndarray | Output]:
        j = self.run.loop_index(k)
        in_exposure = j >= self.params.exposure_start
        measure = j < 0 or j % self.params.metrics_every == 0
        opds = self._paths(layers)
        if self.batch is not None:  # every target at once, bit for bit the loop below
            self.batch.psfs(opds, self.psf, self.long_exposure if in_exposure else None)
            if measure:
                np.divide(self.psf.reshape(len(self.imagers), -1).max(axis=1), self.peaks, out=self.strehl)
        for i, imager in enumerate(self.imagers if self.batch is None else ()):
            imager.psf(opds[i], out=self.psf[i])
            if measure:
                self.strehl[i] = self.psf[i].max() / imager.diffraction_peak
            if in_exposure:
                self.long_exposure[i] += self.psf[i]
        if in_exposure and measure:
            var_m2, tt_removed_m2 = self.residuals(opds)
            self.variance_sum += var_m2 / self.rad2_to_m2
            self.opd_variance_sum += var_m2
            self.opd_tt_variance_sum += tt_removed_m2
        if in_exposure:
            self.frames += 1
            self.measured_frames += int(measure)
        if j >= 0 and measure:
            if self.n_series == self.strehl_series.shape[0]:
                self.strehl_series = np.concatenate([self.strehl_series, np.zeros_like(self.strehl_series)])
            self.strehl_series[self.n_series] = self.strehl
            self.n_series += 1
        self.iterations = max(j + 1, 0)
        return {"psf": self.psf, "strehl": self.strehl}

    def _results(self, full: bool = True) -> dict:
        """Per-target figures; ``full=False`` skips FWHM and EE (slow), for checkpoints."""
        out = {}
        for i, (t, imager) in enumerate(zip(self.params.targets, self.imagers)):
            le = self.long_exposure[i] / max(self.frames, 1)
            scale = imager.pixel_scale_arcsec
            if self.frames:
                measured = self.measured_frames > 0
                mean_var = self.variance_sum[i] / self.measured_frames if measured else None
                res = {
                    "strehl": metrics.strehl_on_axis(le, imager.diffraction_psf),
                    "strehl_peak": metrics.strehl_from_peak(le, imager.diffraction_psf),
                    "strehl_phase": float(np.exp(-mean_var)) if mean_var is not None else None,
                    "fwhm_arcsec": metrics.fwhm(le, scale) if full else None,
                    "ee50_arcsec": metrics.encircled_energy_radius(le, scale, 0.5) if full else None,
                    "ee80_arcsec": metrics.encircled_energy_radius(le, scale, 0.8) if full else None,
                    "residual_rms_nm": (
                        float(np.sqrt(self.opd_variance_sum[i] / self.measured_frames) * 1e9) if measured else None
                    ),
                    "residual_tt_removed_rms_nm": (
                        float(np.sqrt(self.opd_tt_variance_sum[i] / self.measured_frames) * 1e9) if measured else None
                    ),
                }
            else:
                res = {
                    k: None
                    for k in (
                        "strehl",
                        "strehl_peak",
                        "strehl_phase",
                        "fwhm_arcsec",
                        "ee50_arcsec",
                        "ee80_arcsec",
                        "residual_rms_nm",
                        "residual_tt_removed_rms_nm",
                    )
                }
            out[t.name] = {
                "position_arcsec": [float(v) for v in t.position_arcsec],
                "wavelength_m": float(t.wavelength_m),
                **res,
                "pixel_scale_arcsec": float(scale),
                "exposure_frames": int(self.frames),
                "fits": f"science_{t.name}.fits",
            }
        return out

    def _write(self, results: dict) -> None:
        for i, t in enumerate(self.params.targets):
            r = results[t.name]
            le = (self.long_exposure[i] / max(self.frames, 1)).astype(np.float32)
            cards = {
                "WAVELEN": (t.wavelength_m, "wavelength [m]"),
                "PIXSCALE": (r["pixel_scale_arcsec"], "arcsec per pixel"),
                "TARGET": (t.name, "science target"),
                "POSX": (float(t.position_arcsec[0]), "field position x [arcsec]"),
                "POSY": (float(t.position_arcsec[1]), "field position y [arcsec]"),
                "STREHL": (r["strehl"] if r["strehl"] is not None else -1.0, "long-exposure Strehl (on axis)"),
                "STREHLPK": (
                    r["strehl_peak"] if r["strehl_peak"] is not None else -1.0,
                    "long-exposure Strehl (PSF peak, biased high)",
                ),
                "STREHLPH": (
                    r["strehl_phase"] if r["strehl_phase"] is not None else -1.0,
                    "exp(-mean residual phase variance)",
                ),
                "FWHM": (r["fwhm_arcsec"] if r["fwhm_arcsec"] is not None else -1.0, "FWHM [arcsec]"),
                "RESRMS": (
                    r["residual_rms_nm"] if r["residual_rms_nm"] is not None else -1.0,
                    "residual OPD rms, piston removed [nm]",
                ),
                "RESTTRMS": (
                    r["residual_tt_removed_rms_nm"] if r["residual_tt_removed_rms_nm"] is not None else -1.0,
                    "residual OPD rms, tip-tilt removed [nm]",
                ),
                "NITER": (int(self.iterations), "iterations run"),
                "NEXP": (int(self.frames), "frames in the long exposure"),
                "EXPSTART": (int(self.params.exposure_start), "first iteration in the exposure"),
                "METEVERY": (int(self.params.metrics_every), "STREHLTS: every this many iterations"),
                "TELDIAM": (self.params.telescope_diameter_m, "telescope diameter [m]"),
                "BUNIT": ("", "PSF normalised to sum 1"),
            }
            series = self.strehl_series[: self.n_series, i].copy()
            write_psf_fits(
                self.out_dir / f"science_{t.name}.fits",
                le,
                self.imagers[i].diffraction_psf,
                self.psf[i],
                cards,
                strehl_series=series,
            )

    def checkpoint(self):
        # Strehl only: FWHM and EE cost ~0.5 s and would stall the lockstep pipeline
        self._write(self._results(full=False))

    def finish(self):
        results = self._results(full=self.params.shape_metrics)
        self._write(results)
        return {"science": results}

    # -- checkpoint and resume (aosim.Stage.state / restore) -----------------------------------
    def state(self) -> dict:
        """Return the long-exposure sums, frame counters, Strehl series and last PSFs.

        Returns
        -------
        dict
            ``long_exposure`` (float64 (T, N, N) PSF sum), ``variance_sum`` (rad²),
            ``opd_variance_sum`` and ``opd_tt_variance_sum`` (m²), each (T,) residual-variance
            sums; the frame counters ``frames``, ``measured_frames`` and ``iterations`` (int);
            ``strehl_series`` (float32 (K, T), the Strehl series so far); the last instantaneous
            ``psf`` (float32 (T, N, N)) and ``strehl`` (float32 (T,)).
        """
        return {
            "long_exposure": self.long_exposure,
            "variance_sum": self.variance_sum,
            "opd_variance_sum": self.opd_variance_sum,
            "opd_tt_variance_sum": self.opd_tt_variance_sum,
            "frames": int(self.frames),
            "measured_frames": int(self.measured_frames),
            "iterations": int(self.iterations),
            "strehl_series": self.strehl_series[: self.n_series],
            "psf": self.psf,
            "strehl": self.strehl,
        }

    def restore(self, state: dict) -> None:
        if state["long_exposure"].shape != self.long_exposure.shape:
            raise ValueError(
                f"saved long exposure {state['long_exposure'].shape}, this camera {self.long_exposure.shape}"
            )
        for name in ("long_exposure", "variance_sum", "opd_variance_sum", "opd_tt_variance_sum", "psf", "strehl"):
            getattr(self, name)[...] = state[name]
        self.frames, self.measured_frames = int(state["frames"]), int(state["measured_frames"])
        self.iterations = int(state["iterations"])
        series = state["strehl_series"]
        self.n_series = series.shape[0]
        capacity = self.strehl_series.shape[0]
        while capacity < self.n_series:  # the capacity doubles as in step()
            capacity *= 2
        self.strehl_series = np.zeros((capacity, self.strehl.shape[0]), dtype=np.float32)
        self.strehl_series[: self.n_series] = series
