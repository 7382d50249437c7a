"""Atmosphere service: several von Kármán layers blown by the wind, published as one layer stack.

Output ``layers``: float32 (Σ_ℓ M_ℓ²,) OPD in metres: the layers' square windows (row = y,
column = x) one after the other, with static metadata ``sizes_px`` (the M_ℓ), ``heights_m``,
``pixel_scale_m``, ``kind`` and per-frame ``offsets_px`` (L × [ox, oy]), the fractional position of
the frozen-flow screens (see services.atmos.screens); :func:`aosim.optics.propagation.stack_of`
splits a frame into its windows. Each window covers what its own altitude needs: the pupil plus
every off-axis footprint up to ``field_radius_arcsec`` at that layer's height (a ground layer is
little more than the pupil). Loop frame j is the atmosphere at time j·dt; the wind moves each layer
by v·dt between frames. During a calibration phase (iterations before the loop) the layers are
zero and do not move.

Sharding (manifest ``shards = N``): by layers, contiguous groups; each layer draws from its own
seed (spawned in layer order from the stage's generator) whichever member holds it, and the gather
puts the windows and their ``offsets_px`` back in layer order.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from aosim.errors import ParamError
from aosim.optics.propagation import INTERPOLATIONS, layer_windows
from aosim.compose.params import param
from aosim.optics.units import ARCSEC
from aosim.stage import Out, Output, PortSpec, Stage
from .screens import InfinitePhaseScreen
from .stencil_screen import StencilPhaseScreen


@dataclasses.dataclass
class LayerParams:
    """One turbulent layer. Wind direction: where the wind blows towards, degrees from +x towards +y.

    Parameters
    ----------
    height_m : float, default 0.0
        Altitude above the telescope, metres.
    cn2_fraction : float, default 1.0
        Fraction of the integrated Cn² (0 < · ≤ 1; the layers' fractions sum to 1).
    wind_speed_ms : float, default 0.0
        Wind speed, m/s (0 … 200).
    wind_direction_deg : float, default 0.0
        Where the wind blows towards, degrees from +x towards +y.
    """

    height_m: float = param(0.0, units="m", ge=0.0, doc="altitude above the telescope")
    cn2_fraction: float = param(1.0, units="", gt=0.0, le=1.0, doc="fraction of the integrated Cn²")
    wind_speed_ms: float = param(0.0, units="m/s", ge=0.0, le=200.0)
    wind_direction_deg: float = param(0.0, units="deg")


@dataclasses.dataclass
class AtmosphereParams:
    """Parameters of the atmosphere stage: pupil sampling, turbulence strength, field and layers.

    Parameters
    ----------
    telescope_diameter_m : float
        Pupil diameter D, metres.
    pupil_pixels : int
        Phase pixels across D (sets the pixel scale).
    r0_m : float, default 0.17
        Fried parameter of the whole atmosphere at ``r0_wavelength_m``, metres.
    r0_wavelength_m : float, default 500e-9
        Wavelength at which ``r0_m`` is given, metres.
    L0_m : float, default 25.0
        Von Kármán outer scale, metres.
    field_radius_arcsec : float, default 60.0
        Largest off-axis angle a path may look at, arcsec (sets each layer's window size).
    layers : list of LayerParams, default [LayerParams()]
        The turbulent layers (1 … 64).
    screen_method : str, default "fourier_ar"
        Infinite-screen method: "fourier_ar" (scales to ELT size, services.atmos.screens) or
        "stencil" (the dense 2-D AR reference, small windows).
    interpolation : str, default "cubic"
        How every path reads the layers between their pixels: "cubic" (Keys' cubic convolution,
        16 taps) or "bilinear" (4 taps, as most simulators), which smooths the phase more at the
        pixel scale (docs/physics.md, *Reading the layers between pixels*).
    """

    telescope_diameter_m: float = param(units="m", gt=0.0, doc="pupil diameter D")
    pupil_pixels: int = param(units="px", gt=1, doc="phase pixels across D (sets the pixel scale)")
    r0_m: float = param(0.17, units="m", gt=0.0, doc="Fried parameter at r0_wavelength_m, whole atmosphere")
    r0_wavelength_m: float = param(500e-9, units="m", gt=0.0)
    L0_m: float = param(25.0, units="m", gt=0.0, doc="von Kármán outer scale")
    field_radius_arcsec: float = param(60.0, units="arcsec", ge=0.0, doc="largest off-axis angle a path may look at")
    layers: list[LayerParams] = param(default_factory=lambda: [LayerParams()], min_len=1, max_len=64)
    screen_method: str = param(
        "fourier_ar",
        choices=("fourier_ar", "stencil"),
        doc="infinite-screen method: fourier_ar (scales to ELT size, "
        "services.atmos.screens) or stencil (the dense 2-D AR reference, small windows)",
    )
    interpolation: str = param(
        "cubic",
        choices=INTERPOLATIONS,
        doc="how paths read the layers between pixels: cubic (Keys, 16 taps) or bilinear (4 taps: "
        "more smoothing at the pixel scale, as most simulators)",
    )

    def validate(self) -> None:
        """Check the parameters together.

        Raises
        ------
        ParamError
            The layers' ``cn2_fraction`` values do not sum to 1 (within 10⁻³).
        """
        total = sum(layer.cn2_fraction for layer in self.layers)
        if abs(total - 1.0) > 1e-3:
            raise ParamError(f"layers: cn2_fraction values must sum to 1, they sum to {total:.6g}")

    @property
    def pixel_scale_m(self) -> float:
        """Phase pixel scale D / pupil_pixels, in metres."""
        return self.telescope_diameter_m / self.pupil_pixels

    def window_pixels(self, height_m: float | None = None) -> int:
        """Return the window size M of a layer: the pupil plus the largest off-axis shift on both sides.

        Plus an interpolation margin of 4 pixels.

        Parameters
        ----------
        height_m : float, optional
            Layer altitude in metres; None: the highest layer.

        Returns
        -------
        int
            M in pixels.
        """
        h = max(layer.height_m for layer in self.layers) if height_m is None else height_m
        shift = h * self.field_radius_arcsec * ARCSEC / self.pixel_scale_m
        return int(self.pupil_pixels + 2 * math.ceil(shift) + 4)

    def window_sizes(self) -> list[int]:
        """Return the window size M_ℓ of every layer, in layer order.

        Returns
        -------
        list of int
            M_ℓ in pixels.
        """
        return [self.window_pixels(layer.height_m) for layer in self.layers]


def _layer_range(n_layers: int, shard) -> tuple[int, int]:
    """Layers a … b − 1 of one shard: contiguous, as equal in number as they divide."""
    return shard.index * n_layers // shard.count, (shard.index + 1) * n_layers // shard.count


class Atmosphere(Stage):
    """Frozen-flow multi-layer von Kármán atmosphere (infinite screens: services.atmos.screens).

    Parameters
    ----------
    name : str
        Service name.
    params : AtmosphereParams
        The stage's parameters.
    run : aosim.stage.RunInfo
        Run-wide settings (time step dt_s: the wind moves each layer by v·dt per frame).
    """

    inputs = {}
    outputs = {"layers": Out(units="m", doc="(Σ M_ℓ²,) OPD windows, one per layer (meta sizes_px)")}
    Params = AtmosphereParams

    @classmethod
    def output_specs(cls, params, run, input_specs):
        sizes = params.window_sizes()
        meta = {
            "kind": "atmosphere",
            "heights_m": [lay.height_m for lay in params.layers],
            "sizes_px": sizes,
            "pixel_scale_m": params.pixel_scale_m,
            "interpolation": params.interpolation,
        }
        return {"layers": PortSpec((sum(m * m for m in sizes),), "float32", "m", meta)}

    # -- sharding by layers (manifest shards = N): each member blows its own layers -------------
    @classmethod
    def shard_parts(cls, params):
        return len(params.layers)

    @classmethod
    def shard_output_specs(cls, params, run, input_specs, shard):
        a, b = _layer_range(len(params.layers), shard)
        return cls.output_specs(dataclasses.replace(params, layers=params.layers[a:b]), run, input_specs)

    @classmethod
    def gather(cls, params, port, parts):
        return Output(
            np.concatenate([f.array for f in parts]), {"offsets_px": [o for f in parts for o in f.meta["offsets_px"]]}
        )

    def setup(self, ctx):
        seeds = ctx.rng.bit_generator.seed_seq.spawn(len(self.params.layers))  # one per layer of the whole
        if self.shard is not None:  # this member's layers only, each from its own seed as when whole
            a, b = _layer_range(len(self.params.layers), self.shard)
            self.params = dataclasses.replace(self.params, layers=self.params.layers[a:b])
            seeds = seeds[a:b]
        p = self.params
        sizes = p.window_sizes()
        self.out = np.empty(sum(m * m for m in sizes), dtype=np.float32)
        self.windows = layer_windows(self.out, sizes)
        self.published = self.out.view()  # what consumers get: read-only, as inputs are (aosim.stage)
        self.published.flags.writeable = False
        self.screens = []
        for i, (layer, M, seed) in enumerate(zip(p.layers, sizes, seeds)):
            ctx.report_setup(f"building layer {i + 1}/{len(sizes)} ({M} px)")
            self.screens.append(self._screen(layer, M, seed))
        dt = self.run.dt_s
        self.shifts = [
            (
                layer.wind_speed_ms * dt * math.cos(math.radians(layer.wind_direction_deg)),
                layer.wind_speed_ms * dt * math.sin(math.radians(layer.wind_direction_deg)),
            )
            for layer in p.layers
        ]
        self.offsets = np.zeros((len(p.layers), 2))
        self._copied: list[int | None] = [None] * len(self.screens)  # window_moves of what self.out holds

    def _screen(self, layer: LayerParams, n_px: int, seed):
        """One layer's infinite screen, n_px across, drawn from its own seed sequence."""
        p = self.params
        r0_layer = p.r0_m * layer.cn2_fraction ** (-3 / 5)
        rng = np.random.Generator(np.random.PCG64(seed))
        if p.screen_method == "stencil":
            return StencilPhaseScreen(n_px, p.pixel_scale_m, r0_layer, p.L0_m, rng, r0_wavelength_m=p.r0_wavelength_m)
        return InfinitePhaseScreen(
            n_px,
            p.pixel_scale_m,
            r0_layer,
            p.L0_m,
            rng,
            r0_wavelength_m=p.r0_wavelength_m,
            wind_direction_deg=layer.wind_direction_deg,
        )

    live_params = ("layers",)

    def params_changed(self, path: str) -> None:
        if not any(path.endswith(f) for f in ("wind_speed_ms", "wind_direction_deg")):
            raise ParamError(f"{path}: only wind speed and direction change while running")
        dt = self.run.dt_s
        self.shifts = [
            (
                layer.wind_speed_ms * dt * math.cos(math.radians(layer.wind_direction_deg)),
                layer.wind_speed_ms * dt * math.sin(math.radians(layer.wind_direction_deg)),
            )
            for layer in self.params.layers
        ]
        # A Fourier-AR strip grows along one axis and is periodic across it: when the wind turns
        # past 45° the turbulence would start to repeat, so that layer is drawn anew (continuing
        # its random stream; the layer's turbulence changes discontinuously at this iteration).
        for i, (layer, screen) in enumerate(zip(self.params.layers, self.screens)):
            if isinstance(screen, InfinitePhaseScreen):
                theta = math.radians(layer.wind_direction_deg)
                axis = "x" if abs(math.cos(theta)) >= abs(math.sin(theta)) else "y"
                if axis != screen.grows_along:
                    self._copied[i] = None
                    self.screens[i] = InfinitePhaseScreen(
                        screen.n_px,
                        screen.pixel_scale_m,
                        screen.r0_m,
                        screen.L0_m,
                        screen.rng,
                        r0_wavelength_m=screen.r0_wavelength_m,
                        wind_direction_deg=layer.wind_direction_deg,
                    )

    def step(self, k):
        j = self.run.loop_index(k)
        if j < 0:
            # calibration (e.g. the interaction matrix): the atmosphere is off and does not move
            self.out[...] = 0.0
            self.offsets[...] = 0.0
            self._copied = [None] * len(self.screens)
            return {"layers": Output(self.published, {"offsets_px": self.offsets.tolist()})}
        for i, screen in enumerate(self.screens):
            if j > 0:
                screen.advance(self.shifts[i])
            # between whole-pixel crossings only the offsets move: the window published last is still
            # this one (published read-only, so no consumer in this process can have written into it)
            if self._copied[i] != screen.window_moves:
                screen.copy_window(self.windows[i])
                self._copied[i] = screen.window_moves
            self.offsets[i] = screen.offset_px
        return {"layers": Output(self.published, {"offsets_px": self.offsets.tolist()})}

    # -- checkpoint and resume (aosim.Stage.state / restore) -----------------------------------
    def state(self) -> dict:
        """Return every layer's screen state (buffers, position, offsets, generator) and the offsets published.

        Returns
        -------
        dict
            ``screens``: list of each screen's ``state()``, in layer order; ``offsets``: float64
            (L, 2) [ox, oy] pixels.
        """
        return {"screens": [screen.state() for screen in self.screens], "offsets": self.offsets}

    def restore(self, state: dict) -> None:
        if len(state["screens"]) != len(self.screens):
            raise ValueError(f"{len(state['screens'])} saved layers, this atmosphere has {len(self.screens)}")
        for screen, saved in zip(self.screens, state["screens"]):
            screen.restore(saved)
        self._copied = [None] * len(self.screens)
        self.offsets[...] = state["offsets"]
