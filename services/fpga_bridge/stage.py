"""FPGABridgeWFS: the Shack-Hartmann WFS with its work handed to an accelerator device process.

Same ports, parameters and image model as services.wfs.ShackHartmannWFS (swap its ``impl`` line
alone): both stages are built from the same parts of :mod:`aosim.optics.shack_hartmann_sensor`
(line of sight → spots → detector → centroider); this one replaces parts by a device
(parameter ``device``, PROTOCOL.md):

* "emulated": the fixed-point FPGA centroider. Image creation (spots, detector noise) stays in
  software with the very same ShackHartmann parts; the spot images go to the device as FRAME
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

import numpy as np

from aosim.errors import AosimError, ParamError
from aosim.optics import shack_hartmann_sensor as sh
from aosim.optics.shack_hartmann_sensor import ShackHartmannParams, ShackHartmannParts
from aosim.compose.params import param
from aosim.stage import Stage
from aosim.services.fpga_bridge import fixedpoint as fx
from aosim.services.fpga_bridge.client import DeviceClient
from aosim.services.fpga_bridge.phase_pipeline import gpu_available, tables_from_sensor


def resolve_device(device: str) -> str:
    """The device kind "auto" stands for here: "gpu" where CuPy can run on a GPU, else "emulated"."""
    if device != "auto":
        return device
    return "gpu" if gpu_available()[0] else "emulated"


@dataclasses.dataclass
class FPGABridgeParams(ShackHartmannParams):
    device: str = param(
        "auto",
        choices=("auto", "emulated", "gpu", "array-cpu"),
        doc="auto: 'gpu' where CuPy sees a GPU, else 'emulated' (fixed-point FPGA)",
    )
    pixel_bits: int = param(16, ge=1, le=fx.MAX_PIXEL_BITS, doc="unsigned pixel word width")
    pixel_gain: float = param(
        0.0, ge=0.0, units="LSB/e-", doc="0: auto = (2^pixel_bits − 1) / photons of a full sub-aperture"
    )
    acc_bits: int = param(48, ge=2, le=fx.MAX_ACC_BITS, doc="accumulator width (Σ I unsigned, Σ x·I signed)")
    frac_bits: int = param(10, ge=0, le=fx.MAX_FRAC_BITS, doc="fractional bits of the centroid output")
    out_bits: int = param(24, ge=2, le=fx.MAX_OUT_BITS, doc="signed centroid / slope word width")
    timeout_s: float = param(5.0, gt=0.0, units="s", doc="longest wait for any device reply")

    def validate(self):
        super().validate()
        if self.centroider == "wcog" and self.device == "emulated":
            raise ParamError(
                "centroider: the emulated FPGA device implements 'cog' and 'tcog' only, not 'wcog' "
                "(the 'gpu' and 'array-cpu' devices do all three)"
            )


class FPGABridgeWFS(Stage):
    """Shack-Hartmann WFS whose centroids come from a fixed-point device over PROTOCOL.md v1."""

    inputs = sh.INPUTS
    outputs = sh.OUTPUTS
    Params = FPGABridgeParams
    live_params = sh.LIVE_PARAMS
    client: DeviceClient | None = None  # the device connection, from setup until finish/close

    @classmethod
    def output_specs(cls, params, run, input_specs):
        # "auto": the interaction-matrix cache must not mix the devices it may pick on different machines
        variant = resolve_device(params.device) if params.device == "auto" else None
        return sh.port_specs(params, input_specs, f"{cls.__module__}.{cls.__qualname__}", key_variant=variant)

    def setup(self, ctx):
        p = self.params
        self.client = None
        self.parts = ShackHartmannParts(p, self.run.dt_s)
        self.sensor = self.parts.sensor
        self.rng = ctx.rng
        self.kind = resolve_device(p.device)
        if p.device == "auto":
            (ctx.log or print)(f"[{self.name}] device auto → {self.kind} ({gpu_available()[1]})")
        if self.kind == "emulated" and p.centroider == "wcog":
            raise ParamError(
                f"{self.name}.centroider: 'wcog' needs the 'gpu' or 'array-cpu' device; "
                "the emulated FPGA (chosen by device = 'auto' here: no GPU) does cog and tcog only"
            )
        self.client = DeviceClient(self.kind, timeout_s=p.timeout_s)
        self.client.hello()
        if self.kind == "emulated":
            self.design = fx.design_for_sensor(
                self.sensor,
                p.pixel_bits,
                p.frac_bits,
                p.acc_bits,
                p.out_bits,
                flux=self.parts.flux,
                pixel_gain=p.pixel_gain,
                centroider=p.centroider,
                threshold=p.threshold,
            )
            self.client.configure(**self.design)
        else:
            self.device_seed = int(self.rng.integers(2**32))  # the device draws the noise (RandomState seed range)
            self.client.configure_phase(tables_from_sensor(self.sensor, self.parts.detector), self.device_seed)
        self.flags_seen = 0
        self.frames = 0

    def control_arrays(self) -> dict:
        return {"reference": self.sensor.reference}

    def params_changed(self, path: str) -> None:
        self.parts.noise_changed()  # flux (sent with every frame) and the detector model
        if self.kind != "emulated" and self.client is not None and path.split(".")[0] == "read_noise_e":
            self.client.configure_phase(tables_from_sensor(self.sensor, self.parts.detector), self.device_seed)
        # emulated: the device's pixel gain stays as configured

    def step(self, k, layers):
        parts, sensor = self.parts, self.sensor
        opd = parts.path_opd(layers)
        noisy = self.params.noise and self.run.loop_index(k) >= 0
        want_spots = k % self.outputs["spots"].every == 0
        if self.kind == "emulated":
            # spots and detector in software, centroider on the device
            spots = sensor.spots(opd, flux=parts.flux)
            frame = sensor.expose(spots, parts.detector, self.rng, noise=True) if noisy else spots
            sensor.last_frame = frame
            words, lsb_px, flags = self.client.frame(frame)
            self.flags_seen |= flags
            np.multiply(words, np.float32(sensor.pixel_scale_rad * lsb_px), out=parts.slopes, casting="unsafe")
        else:
            # the whole chain on the device; the reference is subtracted here
            cents, images = self.client.frame_phase(opd, parts.flux, noisy, want_images=want_spots)
            if images is not None:
                sensor.last_frame = images
            sensor.slopes_from_centroids(cents, out=parts.slopes)
        self.frames += 1
        out = {"slopes": parts.slopes}
        if want_spots:
            out["spots"] = sensor.mosaic(sensor.last_frame)
        return out

    def finish(self) -> dict:
        info = {}
        if self.client is not None:
            info = {
                "wfs_device": {
                    self.name: {
                        "kind": self.kind,
                        "device": self.client.name,
                        "frames": self.frames,
                        "flags": self.flags_seen,
                    }
                }
            }
            self.client.close()
            self.client = None
        return info

    def close(self) -> None:
        self.finish()

    # -- checkpoint and resume (aosim.Stage.state / restore) -----------------------------------
    def state(self) -> dict:
        """Emulated device: the noise generator (the image and its noise are made here; the
        fixed-point centroider keeps nothing between frames), the reference, the counters. The
        "gpu" and "array-cpu" devices draw the noise in the device process, whose generator
        PROTOCOL.md v1 cannot read back: with noise on they cannot be checkpointed (an error)."""
        if self.kind != "emulated" and self.params.noise:
            raise AosimError(
                f"{self.name}: device {self.kind!r} with noise on cannot be checkpointed (its noise "
                f"generator lives in the device process); use run.checkpoint_every = 0, or "
                f"device = 'emulated'"
            )
        return {
            "rng": self.rng.bit_generator.state,
            "reference": self.sensor.reference,
            "frames": int(self.frames),
            "flags_seen": int(self.flags_seen),
        }

    def restore(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.sensor.reference[...] = state["reference"]
        self.frames, self.flags_seen = int(state["frames"]), int(state["flags_seen"])
