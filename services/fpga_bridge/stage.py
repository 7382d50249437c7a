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
from aosim.optics.propagation import prefer_kernels_for
from aosim.optics.shack_hartmann_sensor import ShackHartmannParams, ShackHartmannParts
from aosim.compose.params import param
from aosim.stage import Stage
from . import fixedpoint as fx
from .client import DeviceClient
from .phase_pipeline import gpu_available, tables_from_sensor


def resolve_device(device: str) -> str:
    """Return the device kind "auto" stands for here: "gpu" where CuPy can run on a GPU, else "emulated".

    Parameters
    ----------
    device : str
        The ``device`` parameter: "auto", "emulated", "gpu" or "array-cpu".

    Returns
    -------
    str
        ``device`` itself unless it is "auto".
    """
    if device != "auto":
        return device
    return "gpu" if gpu_available()[0] else "emulated"


@dataclasses.dataclass
class FPGABridgeParams(ShackHartmannParams):
    """Parameters of the FPGA bridge WFS: those of the software Shack-Hartmann WFS, plus the device's.

    Parameters
    ----------
    telescope_diameter_m : float
        Pupil diameter D, metres.
    pupil_pixels : int
        Phase pixels across D.
    obstruction_ratio : float, default 0.0
        Central obstruction, fraction of D (0 ≤ · < 1).
    n_subaps : int, default 16
        Sub-apertures across the pupil (must divide ``pupil_pixels``).
    pixels_per_subap : int, default 8
        Detector pixels P per sub-aperture side.
    pixel_scale_arcsec : float, default 0.25
        Detector pixel scale, arcsec per pixel.
    wavelength_m : float, default 600e-9
        WFS wavelength, metres.
    valid_threshold : float, default 0.5
        Illuminated fraction for a valid sub-aperture.
    centroider : str, default "cog"
        "cog", "tcog" or "wcog" ("wcog" needs the "gpu" or "array-cpu" device).
    threshold : float, default 0.0
        tcog: fraction of each spot's maximum.
    weights_fwhm_px : float, default 0.0
        wcog: Gaussian weight FWHM, detector pixels.
    phase_oversampling : int, default 1
        Phase samples per pupil pixel side (1 … 4); > 1 pushes the spot aliasing period out.
    position_arcsec : list of float, default [0.0, 0.0]
        Guide-star direction [x, y], arcsec.
    lgs_altitude_m : float, default 0.0
        Laser guide star altitude, metres; 0: natural guide star at infinity.
    magnitude : float, default 8.0
        Guide-star magnitude.
    zero_point_ph_s_m2 : float, default 1e10
        Magnitude-0 flux over the band, photons/s/m².
    throughput : float, default 0.5
        Optics and detector QE.
    integration_time_s : float, default 0.0
        Exposure time, seconds; 0: the run's time step.
    read_noise_e : float, default 0.0
        Read noise, e⁻ rms per pixel.
    sky_ph_s_m2_arcsec2 : float, default 0.0
        Sky background, photons/s/m²/arcsec².
    gain_e_per_adu : float, default 0.0
        ADC gain, e⁻/ADU; 0: no quantisation.
    bits : int, default 0
        ADC depth (0 … 32); 0: no upper clip.
    noise : bool, default False
        Photon, read and sky noise (never during calibration).
    return_flux_ph_s_m2 : float, default 0.0
        Laser guide star return flux at the entrance pupil (before throughput), photons/s/m²;
        0: the flux of a star of ``magnitude``.
    sodium_thickness_m : float, default 0.0
        FWHM of a Gaussian sodium profile centred on ``lgs_altitude_m`` (spot elongation), metres;
        0: a thin layer, no elongation.
    sodium_heights_m : list of float, default []
        Explicit sodium profile: heights above the telescope, metres (replaces
        ``sodium_thickness_m``).
    sodium_weights : list of float, default []
        Relative weights of ``sodium_heights_m`` (default equal).
    launch_position_m : list of float, default [0.0, 0.0]
        Laser launch position [x, y] in the pupil from its centre, metres (elongation points away
        from it).
    remove_tip_tilt : bool, default False
        Subtract the mean x and y slopes over the valid sub-apertures (LGS tip-tilt
        indetermination; take tip-tilt from an NGS sensor). False: the LGS measures tip-tilt
        (ideal case).
    device : str, default "auto"
        "auto", "emulated", "gpu" or "array-cpu"; auto: "gpu" where CuPy sees a GPU, else
        "emulated" (fixed-point FPGA).
    pixel_bits : int, default 16
        Unsigned pixel word width of the emulated device.
    pixel_gain : float, default 0.0
        Quantiser gain, LSB per e⁻; 0: auto = (2^pixel_bits − 1) / photons of a full sub-aperture.
    acc_bits : int, default 48
        Accumulator width (Σ I unsigned, Σ x·I signed).
    frac_bits : int, default 10
        Fractional bits of the centroid output.
    out_bits : int, default 24
        Signed centroid / slope word width.
    timeout_s : float, default 5.0
        Longest wait for any device reply, seconds.
    """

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
        """Check the parameters together (those of ShackHartmannParams, then the device's).

        Raises
        ------
        ParamError
            ``centroider`` is "wcog" with the "emulated" device, or a ShackHartmannParams check fails.
        """
        super().validate()
        if self.centroider == "wcog" and self.device == "emulated":
            raise ParamError(
                "centroider: the emulated FPGA device implements 'cog' and 'tcog' only, not 'wcog' "
                "(the 'gpu' and 'array-cpu' devices do all three)"
            )


class FPGABridgeWFS(Stage):
    """Shack-Hartmann WFS whose centroids come from a fixed-point device over PROTOCOL.md v1.

    Parameters
    ----------
    name : str
        Service name (in messages and in summary.json's ``wfs_device``).
    params : FPGABridgeParams
        The stage's parameters.
    run : aosim.stage.RunInfo
        Run-wide settings (time step, iterations, calibration iterations).
    """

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
        prefer_kernels_for(self.run.iterations)  # compiled layer reads for a long run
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
        parts, sensor, client = self.parts, self.sensor, self.client
        if client is None:
            raise AosimError(f"{self.name}: no device connection (step before setup, or after finish/close)")
        opd = parts.path_opd(layers)
        noisy = self.params.noise and self.run.loop_index(k) >= 0
        want_spots = k % self.outputs["spots"].every == 0
        if self.kind == "emulated":
            # spots and detector in software, centroider on the device
            spots = sensor.spots(opd, flux=parts.flux)
            frame = sensor.expose(spots, parts.detector, self.rng, noise=True) if noisy else spots
            sensor.last_frame = frame
            words, lsb_px, flags = client.frame(frame)
            self.flags_seen |= flags
            np.multiply(words, np.float32(sensor.pixel_scale_rad * lsb_px), out=parts.slopes, casting="unsafe")
        else:
            # the whole chain on the device; the reference is subtracted here
            cents, images = client.frame_phase(opd, parts.flux, noisy, want_images=want_spots)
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
        """Return what a checkpoint needs: the noise generator, the reference, the counters.

        Emulated device: the image and its noise are made here; the fixed-point centroider keeps
        nothing between frames. The "gpu" and "array-cpu" devices draw the noise in the device
        process, whose generator PROTOCOL.md v1 cannot read back: with noise on they cannot be
        checkpointed (an error).

        Returns
        -------
        dict
            ``rng`` (the generator's state), ``reference`` (float32 (2·n_valid,) slopes, rad),
            ``frames`` and ``flags_seen`` (int).

        Raises
        ------
        AosimError
            The device is "gpu" or "array-cpu" and noise is on.
        """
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
