"""FPGABridgeWFS: the Shack-Hartmann WFS with centroiding offloaded to a (emulated) FPGA device.

Same ports, parameters and image model as services.wfs.ShackHartmannWFS (swap its ``impl`` line
alone); image creation (spots, detector noise) stays in software with the very same
ShackHartmann object; the spot images go to the device process as FRAME messages and the
device's fixed-point SLOPES (centroid − reference, in Q(frac_bits) pixels; the reference is
subtracted ON THE DEVICE from the CONFIGURE table) come back and are scaled to radians here.
See PROTOCOL.md.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from aosim.errors import ParamError
from aosim.optics.propagation import stack_of, sum_stacks
from aosim.runtime.params import param
from services.fpga_bridge import fixedpoint as fx
from services.fpga_bridge.client import DeviceClient
from services.wfs.stage import ShackHartmannParams, ShackHartmannWFS


@dataclasses.dataclass
class FPGABridgeParams(ShackHartmannParams):
    device: str = param("emulated", choices=("emulated", "gpu"), doc="'gpu' is not built yet")
    pixel_bits: int = param(16, ge=1, le=fx.MAX_PIXEL_BITS, doc="unsigned pixel word width")
    pixel_gain: float = param(0.0, ge=0.0, units="LSB/e-",
                              doc="0: auto = (2^pixel_bits − 1) / photons of a full sub-aperture")
    acc_bits: int = param(48, ge=2, le=fx.MAX_ACC_BITS, doc="accumulator width (Σ I unsigned, Σ x·I signed)")
    frac_bits: int = param(10, ge=0, le=fx.MAX_FRAC_BITS, doc="fractional bits of the centroid output")
    out_bits: int = param(24, ge=2, le=fx.MAX_OUT_BITS, doc="signed centroid / slope word width")
    timeout_s: float = param(5.0, gt=0.0, units="s", doc="longest wait for any device reply")

    def validate(self):
        super().validate()
        if self.centroider == "wcog":
            raise ParamError("centroider: the FPGA device implements 'cog' and 'tcog' only, not 'wcog'")


class FPGABridgeWFS(ShackHartmannWFS):
    """Shack-Hartmann WFS whose centroids come from a fixed-point device over PROTOCOL.md v1."""

    inputs = ShackHartmannWFS.inputs
    outputs = ShackHartmannWFS.outputs
    Params = FPGABridgeParams

    def setup(self, ctx):
        super().setup(ctx)
        p = self.params
        self.client = None
        self.design = fx.design_for_sensor(self.sensor, p.pixel_bits, p.frac_bits, p.acc_bits, p.out_bits,
                                           flux=self.flux, pixel_gain=p.pixel_gain, centroider=p.centroider,
                                           threshold=p.threshold)
        self.client = DeviceClient(p.device, timeout_s=p.timeout_s)
        self.client.hello()
        self.client.configure(**self.design)
        self.flags_seen = 0
        self.frames = 0

    def params_changed(self, path: str) -> None:
        super().params_changed(path)   # flux changes; the device's pixel gain stays as configured

    def step(self, k, layers):
        p = self.params
        opd = sum_stacks([stack_of(f) for f in layers], self.pixel_m, self.direction, p.pupil_pixels,
                         self.opd, self.scratch, p.source_altitude_m)
        noisy = p.noise and self.run.loop_index(k) >= 0
        sensor = self.sensor
        spots = sensor.spots(opd, flux=self.flux)
        frame = self.detector.expose(spots, self.rng, noise=True, fraction=sensor.illuminated_fraction,
                                     out=sensor._frame) if noisy else spots
        sensor.last_frame = frame
        words, lsb_px, flags = self.client.frame(frame)
        self.flags_seen |= flags
        self.frames += 1
        np.multiply(words, np.float32(sensor.pixel_scale_rad * lsb_px), out=self.slopes, casting="unsafe")
        out = {"slopes": self.slopes}
        if k % self.outputs["spots"].every == 0:
            out["spots"] = sensor.mosaic(sensor.last_frame)
        return out

    def finish(self) -> dict:
        if getattr(self, "client", None) is not None:
            self.client.close()
            self.client = None
        return {}

    def close(self) -> None:
        self.finish()
