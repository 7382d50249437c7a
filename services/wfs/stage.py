"""Shack-Hartmann WFS service: path OPD towards a guide star -> spots -> slopes.

Inputs ``layers``: layer stacks (atmosphere, DM surfaces at delay 1) summed along the guide-star
direction (natural guide star at infinity, or a laser guide star at ``lgs_altitude_m`` with the cone
effect). Outputs ``slopes``: float32 (2·n_valid,) radians of spot motion on sky ([sx…, sy…], valid
sub-apertures in row-major order, flat-wavefront reference subtracted); ``spots``: the detector
mosaic (e⁻) every 10th iteration, for viewers. Noise is off during calibration.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math

import numpy as np

from aosim.errors import ParamError
from aosim.optics.propagation import check_footprint, stack_of, sum_stacks
from aosim.optics.pupil import make_pupil
from aosim.runtime.params import param, to_plain
from aosim.stage import In, Out, PortSpec, Stage
from services.wfs.detector import Detector, sky_photons_per_pixel, star_photons
from services.wfs.shack_hartmann import ShackHartmann, valid_subapertures

ARCSEC = math.pi / 180 / 3600
#: parameters that change the detector noise only, not the noiseless response (not in the calibration key)
NOISE_ONLY = {"magnitude", "zero_point_ph_s_m2", "throughput", "integration_time_s", "read_noise_e",
              "sky_ph_s_m2_arcsec2", "noise", "gain_e_per_adu", "bits"}


@dataclasses.dataclass
class ShackHartmannParams:
    telescope_diameter_m: float = param(units="m", gt=0.0)
    pupil_pixels: int = param(units="px", gt=1)
    obstruction_ratio: float = param(0.0, ge=0.0, lt=1.0)
    n_subaps: int = param(16, units="", gt=0, doc="sub-apertures across the pupil")
    pixels_per_subap: int = param(8, units="px", gt=1)
    pixel_scale_arcsec: float = param(0.25, units="arcsec", gt=0.0)
    wavelength_m: float = param(600e-9, units="m", gt=0.0)
    valid_threshold: float = param(0.5, gt=0.0, le=1.0, doc="illuminated fraction for a valid sub-aperture")
    centroider: str = param("cog", choices=("cog", "tcog", "wcog"))
    threshold: float = param(0.0, ge=0.0, doc="tcog: fraction of each spot's maximum")
    weights_fwhm_px: float = param(0.0, units="px", ge=0.0, doc="wcog: Gaussian weight FWHM")
    phase_oversampling: int = param(1, ge=1, le=4, doc="> 1 pushes the spot aliasing period out")
    position_arcsec: list[float] = param(default_factory=lambda: [0.0, 0.0], units="arcsec", min_len=2, max_len=2)
    lgs_altitude_m: float = param(0.0, units="m", ge=0.0, doc="0: natural guide star at infinity")
    magnitude: float = param(8.0, units="mag")
    zero_point_ph_s_m2: float = param(1e10, units="photons/s/m²", gt=0.0, doc="mag-0 flux over the band")
    throughput: float = param(0.5, gt=0.0, le=1.0, doc="optics and detector QE")
    integration_time_s: float = param(0.0, units="s", ge=0.0, doc="0: the run's time step")
    read_noise_e: float = param(0.0, units="e-", ge=0.0)
    sky_ph_s_m2_arcsec2: float = param(0.0, units="photons/s/m²/arcsec²", ge=0.0)
    gain_e_per_adu: float = param(0.0, units="e-/ADU", ge=0.0, doc="0: no quantisation")
    bits: int = param(0, ge=0, le=32)
    noise: bool = param(False, doc="photon, read and sky noise (never during calibration)")

    def validate(self):
        if self.pupil_pixels % self.n_subaps:
            raise ParamError(f"n_subaps: {self.n_subaps} sub-apertures do not tile the {self.pupil_pixels}-px pupil "
                             "(pupil_pixels must be a multiple of n_subaps)")

    @property
    def source_altitude_m(self) -> float:
        return self.lgs_altitude_m if self.lgs_altitude_m > 0 else math.inf

    def pupil(self) -> np.ndarray:
        return make_pupil(self.pupil_pixels, self.telescope_diameter_m, self.obstruction_ratio)


class ShackHartmannWFS(Stage):
    """Shack-Hartmann sensor with diffraction spots on an exact detector grid."""

    inputs = {"layers": In(many=True, default=("atmos.layers", "dm.surface@1"))}
    outputs = {"slopes": Out(units="rad"), "spots": Out(units="e-", every=10)}
    Params = ShackHartmannParams

    @classmethod
    def output_specs(cls, params, run, input_specs):
        pixel = params.telescope_diameter_m / params.pupil_pixels
        check_footprint(input_specs.get("layers"), params.position_arcsec, params.pupil_pixels, pixel,
                        "guide star", params.source_altitude_m)
        valid, _ = valid_subapertures(params.pupil(), params.n_subaps, params.valid_threshold)
        n_valid = int(valid.sum())
        if n_valid == 0:
            raise ParamError("valid_threshold: no sub-aperture is lit enough")
        key_params = {k: v for k, v in to_plain(params).items() if k not in NOISE_ONLY}
        key = hashlib.sha256(json.dumps([f"{cls.__module__}.{cls.__qualname__}", key_params],
                                        sort_keys=True).encode()).hexdigest()[:16]
        side = params.n_subaps * params.pixels_per_subap
        meta = {"kind": "slopes", "n_subaps": params.n_subaps, "subap_pitch_m": params.telescope_diameter_m / params.n_subaps,
                "valid": valid.astype(int).tolist(), "n_valid": n_valid, "calibration_key": key}
        return {"slopes": PortSpec((2 * n_valid,), "float32", "rad", meta),
                "spots": PortSpec((side, side), "float32", "e-", {"kind": "image"})}

    def setup(self, ctx):
        p = self.params
        self.pixel_m = p.telescope_diameter_m / p.pupil_pixels
        self.pupil = p.pupil()
        self.sensor = ShackHartmann(self.pupil, self.pixel_m, p.n_subaps, p.wavelength_m,
                                    p.pixel_scale_arcsec * ARCSEC, p.pixels_per_subap, p.valid_threshold,
                                    centroider=p.centroider, threshold=p.threshold,
                                    weights_fwhm_px=p.weights_fwhm_px or None, phase_oversampling=p.phase_oversampling)
        t = p.integration_time_s or self.run.dt_s
        area = (p.telescope_diameter_m / p.n_subaps) ** 2
        self.flux = star_photons(p.magnitude, p.zero_point_ph_s_m2, t, area, p.throughput)
        sky = sky_photons_per_pixel(p.pixel_scale_arcsec, t, area, p.throughput,
                                    sky_ph_s_m2_arcsec2=p.sky_ph_s_m2_arcsec2) if p.sky_ph_s_m2_arcsec2 else 0.0
        self.detector = Detector(read_noise_e=p.read_noise_e, background_e_per_px=sky,
                                 gain_e_per_adu=p.gain_e_per_adu or None, bits=p.bits or None,
                                 bias_adu=100.0 if p.gain_e_per_adu else 0.0)
        self.rng = ctx.rng
        self.direction = np.array(p.position_arcsec, dtype=float) * ARCSEC
        self.opd = np.zeros((p.pupil_pixels, p.pupil_pixels), np.float32)
        self.scratch = np.zeros_like(self.opd)
        self.slopes = np.zeros(2 * self.sensor.n_valid, np.float32)

    live_params = ("noise", "magnitude", "read_noise_e", "throughput")

    def control_arrays(self) -> dict:
        return {"reference": self.sensor.reference}

    def params_changed(self, path: str) -> None:
        p = self.params
        t = p.integration_time_s or self.run.dt_s
        self.flux = star_photons(p.magnitude, p.zero_point_ph_s_m2, t, (p.telescope_diameter_m / p.n_subaps) ** 2,
                                 p.throughput)
        self.detector.read_noise_e = p.read_noise_e

    def step(self, k, layers):
        p = self.params
        opd = sum_stacks([stack_of(f) for f in layers], self.pixel_m, self.direction, p.pupil_pixels,
                         self.opd, self.scratch, p.source_altitude_m)
        noisy = p.noise and self.run.loop_index(k) >= 0
        self.slopes[...] = self.sensor.measure(opd, detector=self.detector if noisy else None,
                                               rng=self.rng if noisy else None, flux=self.flux, noise=noisy)
        out = {"slopes": self.slopes}
        if k % self.outputs["spots"].every == 0:
            out["spots"] = self.sensor.mosaic(self.sensor.last_frame)
        return out
