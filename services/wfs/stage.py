"""Shack-Hartmann WFS service: path OPD towards a guide star -> spots -> slopes.

Inputs ``layers``: layer stacks (atmosphere, DM surfaces at delay 1) summed along the guide-star
direction (natural guide star at infinity, or a laser guide star at ``lgs_altitude_m`` with the cone
effect). Outputs ``slopes``: float32 (2·n_valid,) radians of spot motion on sky ([sx…, sy…], valid
sub-apertures in row-major order, flat-wavefront reference subtracted; metadata
:class:`aosim.ports.SlopesMeta`); ``spots``: the detector mosaic (e⁻) every 10th iteration, for
viewers (:class:`aosim.ports.ImageMeta`). Noise is off during calibration.

The physics is :mod:`aosim.optics.shack_hartmann_sensor` (parts: line of sight → spots → detector →
centroider); this module is the stage around it.
"""

from __future__ import annotations

from aosim.optics import shack_hartmann_sensor as sh
from aosim.optics.shack_hartmann_sensor import ShackHartmannParams, ShackHartmannParts
from aosim.stage import Stage

__all__ = ["ShackHartmannParams", "ShackHartmannWFS"]


class ShackHartmannWFS(Stage):
    """Shack-Hartmann sensor with diffraction spots on an exact detector grid."""

    inputs = sh.INPUTS
    outputs = sh.OUTPUTS
    Params = ShackHartmannParams
    live_params = sh.LIVE_PARAMS

    @classmethod
    def output_specs(cls, params, run, input_specs):
        return sh.port_specs(params, input_specs, f"{cls.__module__}.{cls.__qualname__}")

    def setup(self, ctx):
        self.parts = ShackHartmannParts(self.params, self.run.dt_s)
        self.sensor = self.parts.sensor
        self.rng = ctx.rng

    def control_arrays(self) -> dict:
        return {"reference": self.sensor.reference}

    def params_changed(self, path: str) -> None:
        self.parts.noise_changed()

    def step(self, k, layers):
        parts = self.parts
        opd = parts.path_opd(layers)
        noisy = self.params.noise and self.run.loop_index(k) >= 0
        parts.slopes[...] = self.sensor.measure(opd, detector=parts.detector if noisy else None,
                                                rng=self.rng if noisy else None, flux=parts.flux, noise=noisy)
        out = {"slopes": parts.slopes}
        if k % self.outputs["spots"].every == 0:
            out["spots"] = self.sensor.mosaic(self.sensor.last_frame)
        return out
