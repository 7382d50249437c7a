"""Deformable-mirror service: commands -> surface, published as a layer at the conjugate altitude.

Input ``commands``: the reconstructor's command vector (metres of OPD per actuator, Zernike
coefficients in metres rms, or tip/tilt in radians); each DM takes its own slice, named in the
frame's :class:`aosim.ports.CommandsMeta`. Outputs ``surface``: float32 (1, M, M) OPD in metres with
``heights_m`` = [altitude], traced by the WFS and science paths like an atmospheric layer; ``state``:
the commands actually applied (after stroke clipping), with the DM geometry and, for a zonal DM, its
influence description in :class:`aosim.ports.DMStateMeta` (what a reconstructor needs to map phase
to commands).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from aosim.errors import ParamError
from aosim.optics.pupil import make_pupil
from aosim.optics.subapertures import valid_subapertures
from aosim.optics.units import ARCSEC
from aosim.ports import CommandsMeta, DMStateMeta, InfluenceMeta, content_key
from aosim.compose.params import param, to_plain
from aosim.stage import In, InputFrame, Out, Output, PortSpec, Stage
from .mirrors import ModalDM, TipTiltMirror, ZonalDM


@dataclasses.dataclass
class DMParams:
    """Parameters of the deformable-mirror service (manifest keys).

    Parameters
    ----------
    telescope_diameter_m : float
        Telescope diameter in metres (> 0).
    pupil_pixels : int
        Pupil sampling in pixels across (> 1).
    kind : {"zonal", "modal", "tiptilt"}, default "zonal"
        Mirror type.
    altitude_m : float, default 0.0
        Conjugate altitude in metres (≥ 0).
    n_actuators : int, default 17
        zonal: actuators across (Fried: sub-apertures + 1).
    coupling : float, default 0.15
        zonal: influence at the neighbouring actuator, in (0, 1).
    active : {"valid_subaps", "pupil", "all"}, default "valid_subaps"
        zonal: corners of valid sub-apertures, of cells touching the pupil, or all.
    valid_threshold : float, default 0.5
        zonal: as the WFS's, for 'valid_subaps'; in (0, 1].
    n_modes : int, default 54
        modal: Zernike modes.
    first_mode : int, default 2
        modal: first Noll index (2: skip piston).
    stroke_m : float, default inf
        Command limit ±stroke, metres (radians for tiptilt).
    field_radius_arcsec : float, default 0.0
        Field radius in arcsec the surface must cover at altitude.
    """

    telescope_diameter_m: float = param(units="m", gt=0.0)
    pupil_pixels: int = param(units="px", gt=1)
    kind: str = param("zonal", choices=("zonal", "modal", "tiptilt"))
    altitude_m: float = param(0.0, units="m", ge=0.0, doc="conjugate altitude")
    n_actuators: int = param(17, gt=1, doc="zonal: actuators across (Fried: sub-apertures + 1)")
    coupling: float = param(0.15, gt=0.0, lt=1.0, doc="zonal: influence at the neighbouring actuator")
    active: str = param(
        "valid_subaps",
        choices=("valid_subaps", "pupil", "all"),
        doc="zonal: corners of valid sub-apertures, of cells touching the pupil, or all",
    )
    valid_threshold: float = param(0.5, gt=0.0, le=1.0, doc="zonal: as the WFS's, for 'valid_subaps'")
    n_modes: int = param(54, gt=0, doc="modal: Zernike modes")
    first_mode: int = param(2, ge=1, doc="modal: first Noll index (2: skip piston)")
    stroke_m: float = param(math.inf, gt=0.0, units="m (rad for tiptilt)", doc="command limit ±stroke")
    field_radius_arcsec: float = param(0.0, units="arcsec", ge=0.0, doc="field the surface must cover at altitude")

    def validate(self):
        """Check the combinations the field constraints cannot express.

        Raises
        ------
        ParamError
            If a zonal mirror with ``active = "valid_subaps"`` has n_actuators − 1 sub-apertures that
            do not tile the pupil's pixels.
        """
        if self.kind == "zonal" and self.pupil_pixels % (self.n_actuators - 1) and self.active == "valid_subaps":
            raise ParamError(
                f"n_actuators: {self.n_actuators - 1} sub-apertures (Fried geometry) do not tile "
                f"the {self.pupil_pixels}-px pupil"
            )

    def window_pixels(self) -> int:
        """Return the surface window's size: the pupil plus the field's shift at altitude and a margin.

        Returns
        -------
        int
            Window size M in pixels (the surface is (1, M, M)).
        """
        pixel = self.telescope_diameter_m / self.pupil_pixels
        shift = self.altitude_m * self.field_radius_arcsec * ARCSEC / pixel
        return int(self.pupil_pixels + 2 * math.ceil(shift) + 4)


def _build(p: DMParams):
    pixel = p.telescope_diameter_m / p.pupil_pixels
    M = p.window_pixels()
    if p.kind == "zonal":
        pitch = p.telescope_diameter_m / (p.n_actuators - 1)
        kwargs = {}
        if p.active == "valid_subaps":
            pupil = make_pupil(p.pupil_pixels, p.telescope_diameter_m)
            kwargs["valid_subapertures"], _ = valid_subapertures(pupil, p.n_actuators - 1, p.valid_threshold)
        elif p.active == "pupil":
            kwargs["pupil_diameter_m"] = p.telescope_diameter_m
        return ZonalDM(p.n_actuators, pitch, p.coupling, grid_px=M, pixel_scale_m=pixel, stroke_m=p.stroke_m, **kwargs)
    if p.kind == "modal":
        return ModalDM(p.n_modes, M, pixel, p.telescope_diameter_m, first_mode=p.first_mode, stroke_m=p.stroke_m)
    return TipTiltMirror(M, pixel, p.telescope_diameter_m, stroke_rad=p.stroke_m)


class DeformableMirror(Stage):
    """Zonal (Fried geometry, Gaussian influence functions), modal (Zernike) or tip-tilt mirror.

    Parameters
    ----------
    name : str
        The service's name in the manifest.
    params : DMParams
        The service's parameters.
    run : RunInfo
        Run-wide settings.
    """

    inputs = {"commands": In(optional=True, default="recon.commands", needs_spec=False)}
    outputs = {"surface": Out(units="m"), "state": Out(units="m")}
    Params = DMParams

    @classmethod
    def output_specs(cls, params, run, input_specs):
        dm = _build(params)
        M = params.window_pixels()
        state = DMStateMeta(
            dm_kind=params.kind,
            n_commands=dm.n_commands,
            altitude_m=params.altitude_m,
            calibration_key=content_key([f"{cls.__module__}.{cls.__qualname__}", to_plain(params)]),
        )
        if params.kind == "zonal":
            influence = InfluenceMeta(
                kind=dm.influence, coupling=dm.coupling, pitch_m=dm.pitch_m, flat_gain=dm.flat_gain
            )
            state = dataclasses.replace(
                state,
                n_actuators=params.n_actuators,
                pitch_m=dm.pitch_m,
                coupling=params.coupling,
                active=dm.active,
                influence=influence,
            )
        surface_meta = {
            "kind": "dm",
            "heights_m": [params.altitude_m],
            "pixel_scale_m": params.telescope_diameter_m / params.pupil_pixels,
        }
        return {
            "surface": PortSpec((1, M, M), "float32", "m", surface_meta),
            "state": PortSpec((dm.n_commands,), "float32", "m", state.to_meta()),
        }

    def setup(self, ctx):
        self.dm = _build(self.params)
        M = self.params.window_pixels()
        self.surface = np.zeros((1, M, M), np.float32)
        self.applied = np.zeros(self.dm.n_commands, np.float32)
        self.offset = np.zeros(self.dm.n_commands, np.float32)  # added to the commands (live-settable)
        self.slice = None
        spec = ctx.input_specs.get("commands")
        if spec is not None:
            self.slice = self._my_slice(spec.meta, spec.shape)

    def _my_slice(self, meta, shape):
        slices = CommandsMeta.from_meta(meta).slices
        if self.name in slices:
            a, b = slices[self.name]
        elif len(slices) <= 1 and shape[0] == self.dm.n_commands:
            a, b = 0, shape[0]
        else:
            raise ParamError(f"dm {self.name}: the command frame has no slice for it ({sorted(slices)})")
        if b - a != self.dm.n_commands:
            raise ParamError(f"dm {self.name}: {b - a} commands sent, the mirror has {self.dm.n_commands}")
        return slice(a, b)

    def step(self, k: int, commands: InputFrame | None) -> dict[str, np.ndarray | Output]:
        if commands is None:
            self.applied[...] = 0.0
        else:
            if self.slice is None:
                self.slice = self._my_slice(commands.meta, commands.array.shape)
            # the state reports what the mirror can do; surface() clips (and counts) once itself
            np.add(commands.array[self.slice], self.offset, out=self.applied)
            np.clip(self.applied, -self.params.stroke_m, self.params.stroke_m, out=self.applied)
        self.dm.surface(self.applied, out=self.surface[0])
        return {"surface": Output(self.surface), "state": self.applied}

    def control_arrays(self) -> dict:
        return {"offset": self.offset, "applied": self.applied}

    def finish(self):
        return {
            "dms": {
                self.name: {
                    "kind": self.params.kind,
                    "n_commands": int(self.dm.n_commands),
                    "saturations": int(self.dm.total_saturations),
                }
            }
        }

    # -- checkpoint and resume (aosim.Stage.state / restore) -----------------------------------
    def state(self) -> dict:
        """Return what a resumed run needs.

        Returns
        -------
        dict
            Applied commands, the live offset, the surface (m) and the saturation counters.
        """
        return {
            "applied": self.applied,
            "offset": self.offset,
            "surface": self.surface,
            "total_saturations": int(self.dm.total_saturations),
            "n_saturated": int(self.dm.n_saturated),
            "saturated": self.dm.saturated,
        }

    def restore(self, state: dict) -> None:
        self.applied[...] = state["applied"]
        self.offset[...] = state["offset"]
        self.surface[...] = state["surface"]
        self.dm.total_saturations = int(state["total_saturations"])
        self.dm.n_saturated = int(state["n_saturated"])
        self.dm.saturated[...] = state["saturated"]
