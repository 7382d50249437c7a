"""Atmosphere service: several von Kármán layers blown by the wind, published as one layer stack.

Output ``layers``: float32 (L, M, M) OPD in metres, one window per layer (row = y, column = x),
with static metadata ``heights_m``, ``pixel_scale_m``, ``kind`` and per-frame ``offsets_px`` (L × [ox, oy]),
the fractional position of the frozen-flow screens (see services.atmos.screens). The window size M
covers the pupil plus every off-axis footprint up to ``field_radius_arcsec`` at the highest layer.
Loop frame j is the atmosphere at time j·dt; the wind moves each layer by v·dt between frames.
During a calibration phase (iterations before the loop) the layers are zero and do not move.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from aosim.errors import ParamError
from aosim.runtime.params import param
from aosim.runtime.stage import Out, Output, PortSpec, Stage
from services.atmos.screens import InfinitePhaseScreen

ARCSEC = math.pi / 180 / 3600


@dataclasses.dataclass
class LayerParams:
    """One turbulent layer. Wind direction: where the wind blows towards, degrees from +x towards +y."""

    height_m: float = param(0.0, units="m", ge=0.0, doc="altitude above the telescope")
    cn2_fraction: float = param(1.0, units="", gt=0.0, le=1.0, doc="fraction of the integrated Cn²")
    wind_speed_ms: float = param(0.0, units="m/s", ge=0.0, le=200.0)
    wind_direction_deg: float = param(0.0, units="deg")


@dataclasses.dataclass
class AtmosphereParams:
    telescope_diameter_m: float = param(units="m", gt=0.0, doc="pupil diameter D")
    pupil_pixels: int = param(units="px", gt=1, doc="phase pixels across D (sets the pixel scale)")
    r0_m: float = param(0.17, units="m", gt=0.0, doc="Fried parameter at r0_wavelength_m, whole atmosphere")
    r0_wavelength_m: float = param(500e-9, units="m", gt=0.0)
    L0_m: float = param(25.0, units="m", gt=0.0, doc="von Kármán outer scale")
    field_radius_arcsec: float = param(60.0, units="arcsec", ge=0.0,
                                       doc="largest off-axis angle a path may look at")
    layers: list[LayerParams] = param(default_factory=lambda: [LayerParams()], min_len=1, max_len=64)

    def validate(self) -> None:
        total = sum(layer.cn2_fraction for layer in self.layers)
        if abs(total - 1.0) > 1e-3:
            raise ParamError(f"layers: cn2_fraction values must sum to 1, they sum to {total:.6g}")

    @property
    def pixel_scale_m(self) -> float:
        return self.telescope_diameter_m / self.pupil_pixels

    def window_pixels(self) -> int:
        """M: pupil plus the largest off-axis shift on both sides plus interpolation margin."""
        h = max(layer.height_m for layer in self.layers)
        shift = h * self.field_radius_arcsec * ARCSEC / self.pixel_scale_m
        return int(self.pupil_pixels + 2 * math.ceil(shift) + 4)


class Atmosphere(Stage):
    """Frozen-flow multi-layer von Kármán atmosphere (infinite screens, Assémat et al. 2006)."""

    inputs = {}
    outputs = {"layers": Out(units="m", doc="(L, M, M) OPD windows")}
    Params = AtmosphereParams

    @classmethod
    def output_specs(cls, params, run, input_specs):
        M = params.window_pixels()
        L = len(params.layers)
        meta = {"kind": "atmosphere", "heights_m": [lay.height_m for lay in params.layers],
                "pixel_scale_m": params.pixel_scale_m}
        return {"layers": PortSpec((L, M, M), "float32", "m", meta)}

    def setup(self, ctx):
        p = self.params
        M = p.window_pixels()
        seeds = ctx.rng.bit_generator.seed_seq.spawn(len(p.layers))
        self.screens = []
        for layer, seed in zip(p.layers, seeds):
            r0_layer = p.r0_m * layer.cn2_fraction ** (-3 / 5)
            self.screens.append(InfinitePhaseScreen(M, p.pixel_scale_m, r0_layer, p.L0_m,
                                                    np.random.Generator(np.random.PCG64(seed)),
                                                    r0_wavelength_m=p.r0_wavelength_m))
        dt = self.run.dt_s
        self.shifts = [(layer.wind_speed_ms * dt * math.cos(math.radians(layer.wind_direction_deg)),
                        layer.wind_speed_ms * dt * math.sin(math.radians(layer.wind_direction_deg)))
                       for layer in p.layers]
        self.out = np.empty((len(p.layers), M, M), dtype=np.float32)
        self.offsets = np.zeros((len(p.layers), 2))

    live_params = ("layers",)

    def params_changed(self, path: str) -> None:
        if not any(path.endswith(f) for f in ("wind_speed_ms", "wind_direction_deg")):
            raise ParamError(f"{path}: only wind speed and direction change while running")
        dt = self.run.dt_s
        self.shifts = [(layer.wind_speed_ms * dt * math.cos(math.radians(layer.wind_direction_deg)),
                        layer.wind_speed_ms * dt * math.sin(math.radians(layer.wind_direction_deg)))
                       for layer in self.params.layers]

    def step(self, k):
        j = self.run.loop_index(k)
        if j < 0:
            # calibration (e.g. the interaction matrix): the atmosphere is off and does not move
            self.out[...] = 0.0
            self.offsets[...] = 0.0
            return {"layers": Output(self.out, {"offsets_px": self.offsets.tolist()})}
        for i, screen in enumerate(self.screens):
            if j > 0:
                screen.advance(self.shifts[i])
            self.out[i] = screen.window
            self.offsets[i] = screen.offset_px
        return {"layers": Output(self.out, {"offsets_px": self.offsets.tolist()})}
