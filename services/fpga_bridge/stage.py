"""FPGABridgeWFS: the Shack-Hartmann WFS with its work handed to an accelerator device process.

Same ports, parameters and image model as services.wfs.ShackHartmannWFS (swap its ``impl`` line
alone). The device (parameter ``device``, PROTOCOL.md):

* "emulated": the fixed-point FPGA centroider. Image creation (spots, detector noise) stays in
  software with the very same ShackHartmann object; the spot images go to the device as FRAME
  messages and its fixed-point SLOPES (centroid − reference in Q(frac_bits) pixels; the reference
  is subtracted ON THE DEVICE from the CONFIGURE table) come back and are scaled to radians here.
* "gpu": the whole sensor on a CUDA GPU with CuPy (phase in, centroids out, float32): batched
  sub-aperture FFTs, pixel integration, detector noise and centroiding. The reference is
  subtracted here, so a live change of the ``reference`` array works as in the software WFS.
* "array-cpu": the GPU program run with NumPy on the CPU (tests; machines without a GPU).
* "auto" (default): "gpu" where CuPy sees a GPU, else "emulated". The choice is logged and
  written to summary.json (``wfs_device``).
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np

from aosim.errors import ParamError
from aosim.optics.propagation import stack_of, sum_stacks
from aosim.runtime.params import param
from services.fpga_bridge import fixedpoint as fx
from services.fpga_bridge.client import DeviceClient
from services.fpga_bridge.phase_pipeline import gpu_available, tables_from_sensor
from services.wfs.stage import ShackHartmannParams, ShackHartmannWFS


def resolve_device(device: str) -> str:
    """The device kind "auto" stands for here: "gpu" where CuPy can run on a GPU, else "emulated"."""
    if device != "auto":
        return device
    return "gpu" if gpu_available()[0] else "emulated"


@dataclasses.dataclass
class FPGABridgeParams(ShackHartmannParams):
    device: str = param("auto", choices=("auto", "emulated", "gpu", "array-cpu"),
                        doc="auto: 'gpu' where CuPy sees a GPU, else 'emulated' (fixed-point FPGA)")
    pixel_bits: int = param(16, ge=1, le=fx.MAX_PIXEL_BITS, doc="unsigned pixel word width")
    pixel_gain: float = param(0.0, ge=0.0, units="LSB/e-",
                              doc="0: auto = (2^pixel_bits − 1) / photons of a full sub-aperture")
    acc_bits: int = param(48, ge=2, le=fx.MAX_ACC_BITS, doc="accumulator width (Σ I unsigned, Σ x·I signed)")
    frac_bits: int = param(10, ge=0, le=fx.MAX_FRAC_BITS, doc="fractional bits of the centroid output")
    out_bits: int = param(24, ge=2, le=fx.MAX_OUT_BITS, doc="signed centroid / slope word width")
    timeout_s: float = param(5.0, gt=0.0, units="s", doc="longest wait for any device reply")

    def validate(self):
        super().validate()
        if self.centroider == "wcog" and self.device == "emulated":
            raise ParamError("centroider: the emulated FPGA device implements 'cog' and 'tcog' only, not 'wcog' "
                             "(the 'gpu' and 'array-cpu' devices do all three)")


class FPGABridgeWFS(ShackHartmannWFS):
    """Shack-Hartmann WFS whose centroids come from a fixed-point device over PROTOCOL.md v1."""

    inputs = ShackHartmannWFS.inputs
    outputs = ShackHartmannWFS.outputs
    Params = FPGABridgeParams

    @classmethod
    def output_specs(cls, params, run, input_specs):
        specs = super().output_specs(params, run, input_specs)
        if params.device == "auto":
            # the interaction-matrix cache must not mix the devices "auto" may pick on different machines
            meta = specs["slopes"].meta
            meta["calibration_key"] = hashlib.sha256(
                f"{meta['calibration_key']}/{resolve_device(params.device)}".encode()).hexdigest()[:16]
        return specs

    def setup(self, ctx):
        super().setup(ctx)
        p = self.params
        self.client = None
        self.kind = resolve_device(p.device)
        if p.device == "auto":
            (ctx.log or print)(f"[{self.name}] device auto → {self.kind} ({gpu_available()[1]})")
        if self.kind == "emulated" and p.centroider == "wcog":
            raise ParamError(f"{self.name}.centroider: 'wcog' needs the 'gpu' or 'array-cpu' device; "
                             "the emulated FPGA (chosen by device = 'auto' here: no GPU) does cog and tcog only")
        self.client = DeviceClient(self.kind, timeout_s=p.timeout_s)
        self.client.hello()
        if self.kind == "emulated":
            self.design = fx.design_for_sensor(self.sensor, p.pixel_bits, p.frac_bits, p.acc_bits, p.out_bits,
                                               flux=self.flux, pixel_gain=p.pixel_gain, centroider=p.centroider,
                                               threshold=p.threshold)
            self.client.configure(**self.design)
        else:
            self.device_seed = int(self.rng.integers(2 ** 32))   # the device draws the noise (RandomState seed range)
            self.client.configure_phase(tables_from_sensor(self.sensor, self.detector), self.device_seed)
        self.flags_seen = 0
        self.frames = 0

    def params_changed(self, path: str) -> None:
        super().params_changed(path)   # flux (sent with every frame) and the detector model
        if self.kind != "emulated" and self.client is not None and path.split(".")[0] == "read_noise_e":
            self.client.configure_phase(tables_from_sensor(self.sensor, self.detector), self.device_seed)
        # emulated: the device's pixel gain stays as configured

    def step(self, k, layers):
        p = self.params
        opd = sum_stacks([stack_of(f) for f in layers], self.pixel_m, self.direction, p.pupil_pixels,
                         self.opd, self.scratch, p.source_altitude_m)
        noisy = p.noise and self.run.loop_index(k) >= 0
        sensor = self.sensor
        want_spots = k % self.outputs["spots"].every == 0
        if self.kind == "emulated":
            spots = sensor.spots(opd, flux=self.flux)
            frame = self.detector.expose(spots, self.rng, noise=True, fraction=sensor.illuminated_fraction,
                                         out=sensor._frame) if noisy else spots
            sensor.last_frame = frame
            words, lsb_px, flags = self.client.frame(frame)
            self.flags_seen |= flags
            np.multiply(words, np.float32(sensor.pixel_scale_rad * lsb_px), out=self.slopes, casting="unsafe")
        else:
            cents, images = self.client.frame_phase(opd, self.flux, noisy, want_images=want_spots)
            if images is not None:
                sensor.last_frame = images
            B, s = sensor.n_valid, np.float32(sensor.pixel_scale_rad)
            np.multiply(cents[:, 0], s, out=self.slopes[:B])      # as ShackHartmann.slopes_from_images
            np.multiply(cents[:, 1], s, out=self.slopes[B:])
            self.slopes -= sensor.reference
        self.frames += 1
        out = {"slopes": self.slopes}
        if want_spots:
            out["spots"] = sensor.mosaic(sensor.last_frame)
        return out

    def finish(self) -> dict:
        info = {}
        if getattr(self, "client", None) is not None:
            info = {"wfs_device": {self.name: {"kind": self.kind, "device": self.client.name,
                                               "frames": self.frames, "flags": self.flags_seen}}}
            self.client.close()
            self.client = None
        return info

    def close(self) -> None:
        self.finish()
