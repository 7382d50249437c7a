"""Shack-Hartmann WFS service: path OPD towards a guide star -> spots -> slopes.

Inputs ``layers``: layer stacks (atmosphere, DM surfaces at delay 1) summed along the guide-star
direction (natural guide star at infinity, or a laser guide star at ``lgs_altitude_m`` with the cone
effect; a sodium profile ``sodium_thickness_m`` or ``sodium_heights_m``/``sodium_weights`` seen from
``launch_position_m`` elongates the spots, ``remove_tip_tilt`` drops the LGS tip-tilt, ``return_flux_ph_s_m2``
sets its photometry: docs/physics.md, "Laser guide stars"). Outputs ``slopes``: float32 (2·n_valid,) radians of spot motion on sky ([sx…, sy…], valid
sub-apertures in row-major order, flat-wavefront reference subtracted; metadata
:class:`aosim.ports.SlopesMeta`); ``spots``: the detector mosaic (e⁻) every 10th iteration, for
viewers (:class:`aosim.ports.ImageMeta`). Noise is off during calibration.

The physics is :mod:`aosim.optics.shack_hartmann_sensor` (parts: line of sight → spots → detector →
centroider); this module is the stage around it.

Noise: each row of sub-apertures draws from its own stream (spawned, in row order, from the stage's
generator), so the draws of a row never depend on which other rows a process holds.

Sharding (manifest ``shards = N``, :mod:`aosim.compose.shards`): by rows of sub-apertures, in bands
of about equal numbers of valid sub-apertures (:func:`aosim.optics.shack_hartmann_sensor.shard_rows`);
a shard's ``slopes`` are [sx…, sy…] of its band, the gather interleaves them back into the whole
vector, bit for bit the unsharded one. Each shard publishes the ``spots`` band of its rows.
"""

from __future__ import annotations

import numpy as np

from aosim.optics import shack_hartmann_sensor as sh
from aosim.optics.propagation import prefer_kernels_for
from aosim.optics.shack_hartmann_sensor import ShackHartmannParams, ShackHartmannParts
from aosim.ports import ImageMeta
from aosim.stage import InputFrame, Output, PortSpec, Stage

__all__ = ["ShackHartmannParams", "ShackHartmannWFS"]


class ShackHartmannWFS(Stage):
    """Shack-Hartmann sensor with diffraction spots on an exact detector grid.

    Parameters
    ----------
    name : str
        The service's name in the manifest.
    params : ShackHartmannParams
        The service's parameters.
    run : RunInfo
        Run-wide settings.
    """

    inputs = sh.INPUTS
    outputs = sh.OUTPUTS
    Params = ShackHartmannParams
    live_params = sh.LIVE_PARAMS

    @classmethod
    def output_specs(cls, params, run, input_specs):
        return sh.port_specs(params, input_specs, f"{cls.__module__}.{cls.__qualname__}")

    @classmethod
    def shard_parts(cls, params):
        # tip-tilt removal takes the mean slope over the whole sensor, which no band of rows sees
        return 0 if params.remove_tip_tilt else sh.lit_rows(params)

    @classmethod
    def shard_output_specs(cls, params, run, input_specs, shard):
        whole = cls.output_specs(params, run, input_specs)  # the footprint is checked as for the whole
        r0, r1 = sh.shard_rows(params, shard.count)[shard.index]
        valid = sh.slopes_meta(params, "").valid
        assert valid is not None  # the sensor's own metadata always carries its mask
        n_valid = int(valid[r0:r1].sum())
        P, S = params.pixels_per_subap, params.n_subaps
        return {
            "slopes": PortSpec((2 * n_valid,), "float32", "rad", {"rows": [r0, r1], "n_valid": n_valid}),
            "spots": PortSpec(((r1 - r0) * P, S * P), "float32", whole["spots"].units, ImageMeta().to_meta()),
        }

    @classmethod
    def gather(cls, params, port, parts):
        halves = [f.array.reshape(2, -1) for f in parts]  # each part is [sx…, sy…] of its rows
        return np.concatenate([h[0] for h in halves] + [h[1] for h in halves])

    def setup(self, ctx):
        prefer_kernels_for(self.run.iterations)  # compiled layer reads for a long run
        rows = None if self.shard is None else sh.shard_rows(self.params, self.shard.count)[self.shard.index]
        self.parts = ShackHartmannParts(self.params, self.run.dt_s, rows=rows)
        self.sensor = self.parts.sensor
        streams = ctx.rng.bit_generator.seed_seq.spawn(self.params.n_subaps)  # one per row, in row order
        self.rng = [np.random.Generator(np.random.PCG64(streams[r])) for r, _, _ in self.sensor.row_blocks]

    def control_arrays(self) -> dict:
        return {"reference": self.sensor.reference}

    def params_changed(self, path: str) -> None:
        self.parts.noise_changed()

    def step(self, k: int, layers: list[InputFrame]) -> dict[str, np.ndarray | Output]:
        parts = self.parts
        opd = parts.path_opd(layers)
        noisy = self.params.noise and self.run.loop_index(k) >= 0
        parts.slopes[...] = self.sensor.measure(
            opd,
            detector=parts.detector if noisy else None,
            rng=self.rng if noisy else None,
            flux=parts.flux,
            noise=noisy,
        )
        out: dict[str, np.ndarray | Output] = {"slopes": parts.slopes}
        if k % self.outputs["spots"].every == 0:
            out["spots"] = self.sensor.mosaic(self.sensor.last_frame)
        return out

    # -- checkpoint and resume (aosim.Stage.state / restore) -----------------------------------
    def state(self) -> dict:
        """Return what a resumed run needs: the noise generators and the slope reference.

        The optics, LGS elongation included, are rebuilt identically by ``setup``, and every other
        buffer is rewritten by each ``step``.

        Returns
        -------
        dict
            ``rng``: the states of the noise generators (one per row of sub-apertures);
            ``reference``: the slope reference, float32 (2·n_valid,) rad (a control client may
            have changed it).
        """
        return {"rng": [g.bit_generator.state for g in self.rng], "reference": self.sensor.reference}

    def restore(self, state: dict) -> None:
        if len(state["rng"]) != len(self.rng):
            raise ValueError(f"{len(state['rng'])} saved noise streams, this sensor has {len(self.rng)}")
        for g, saved in zip(self.rng, state["rng"]):
            g.bit_generator.state = saved
        self.sensor.reference[...] = state["reference"]
