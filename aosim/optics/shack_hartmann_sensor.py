"""A Shack-Hartmann sensor as parameters and composable parts, for every stage that is one.

The parts, in the order light meets them:

1. the line of sight: path OPD (m) towards the guide star through every layer stack
   (:func:`aosim.optics.propagation.sum_stacks`);
2. the spots: :class:`aosim.optics.shack_hartmann.ShackHartmann` (lenslets and exact detector
   sampling, noiseless photons);
3. the detector: :class:`aosim.optics.detector.Detector` (photon, read and sky noise, ADC);
4. the centroider: the sensor's own (``ShackHartmann.slopes_from_images``) or another
   implementation of it (an accelerator), whose centroids ``ShackHartmann.slopes_from_centroids``
   turns into slopes.

:class:`ShackHartmannParams` are the parameters of the software WFS stage (``services.wfs``) and of
any stage that replaces one of these parts (``services.fpga_bridge`` swaps the centroider, or the
whole chain, for a device); :class:`ShackHartmannParts` builds the parts from them once;
:data:`INPUTS`, :data:`OUTPUTS`, :data:`LIVE_PARAMS` and :func:`port_specs` are the ports every such
stage has, with the slope contract (:class:`aosim.ports.SlopesMeta`, :func:`slopes_meta`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from aosim.errors import ParamError
from aosim.optics.detector import Detector, sky_photons_per_pixel, star_photons
from aosim.optics.lgs import SodiumColumn, period_problem
from aosim.optics.propagation import check_footprint, stack_of, sum_stacks
from aosim.optics.pupil import make_pupil
from aosim.optics.shack_hartmann import ShackHartmann
from aosim.optics.subapertures import row_shards, valid_subapertures
from aosim.optics.units import ARCSEC
from aosim.ports import ImageMeta, SlopesMeta, content_key
from aosim.compose.params import param, to_plain
from aosim.stage import In, Out, PortSpec

#: parameters that change the detector noise only, not the noiseless response (not in the calibration key)
NOISE_ONLY = {
    "magnitude",
    "zero_point_ph_s_m2",
    "throughput",
    "integration_time_s",
    "read_noise_e",
    "sky_ph_s_m2_arcsec2",
    "noise",
    "gain_e_per_adu",
    "bits",
    "return_flux_ph_s_m2",
}
#: the laser-guide-star parameters, with the defaults under which a sensor is what it was before them:
#: at these values they stay out of the calibration key, so existing keys (and cached matrices) hold
LGS_DEFAULTS = {
    "sodium_thickness_m": 0.0,
    "sodium_heights_m": [],
    "sodium_weights": [],
    "launch_position_m": [0.0, 0.0],
    "remove_tip_tilt": False,
}


@dataclasses.dataclass
class ShackHartmannParams:
    """Parameters of a Shack-Hartmann WFS stage.

    Pupil, lenslets, detector sampling, centroider, guide star and photometry; the units of each
    are also in its field's metadata.

    Parameters
    ----------
    telescope_diameter_m : float
        Telescope diameter (m), > 0.
    pupil_pixels : int
        Pupil pixels across (px), > 1; a multiple of ``n_subaps``.
    obstruction_ratio : float, default 0.0
        Central obstruction diameter / telescope diameter (dimensionless, 0 ≤ ε < 1).
    n_subaps : int, default 16
        Sub-apertures across the pupil.
    pixels_per_subap : int, default 8
        Detector pixels per sub-aperture side (px), > 1.
    pixel_scale_arcsec : float, default 0.25
        Detector pixel scale (arcsec/pixel), > 0.
    wavelength_m : float, default 600e-9
        WFS wavelength (m), > 0.
    valid_threshold : float, default 0.5
        Illuminated fraction for a valid sub-aperture (0 < t ≤ 1).
    centroider : {"cog", "tcog", "wcog"}, default "cog"
        Centroiding method (see :class:`aosim.optics.centroiding.Centroider`).
    threshold : float, default 0.0
        tcog: fraction of each spot's maximum (≥ 0).
    weights_fwhm_px : float, default 0.0
        wcog: Gaussian weight FWHM (px).
    phase_oversampling : int, default 1
        Phase samples per pupil pixel side, 1 … 4; > 1 pushes the spot aliasing period out.
    position_arcsec : list of float, default [0.0, 0.0]
        Guide-star direction [x, y] (arcsec).
    lgs_altitude_m : float, default 0.0
        Laser guide star altitude (m); 0: natural guide star at infinity.
    magnitude : float, default 8.0
        Guide-star magnitude (mag) in the band of ``zero_point_ph_s_m2``.
    zero_point_ph_s_m2 : float, default 1e10
        Mag-0 flux over the band (photons/s/m²).
    throughput : float, default 0.5
        Optics and detector QE (dimensionless, 0 < τ ≤ 1).
    integration_time_s : float, default 0.0
        Exposure of one frame (s); 0: the run's time step.
    read_noise_e : float, default 0.0
        Read noise (e⁻ rms per pixel).
    sky_ph_s_m2_arcsec2 : float, default 0.0
        Sky flux (photons/s/m²/arcsec²).
    gain_e_per_adu : float, default 0.0
        ADC gain (e⁻/ADU); 0: no quantisation.
    bits : int, default 0
        ADC depth, 0 … 32; 0: no upper clip.
    noise : bool, default False
        Photon, read and sky noise (never during calibration).
    return_flux_ph_s_m2 : float, default 0.0
        Laser guide star return flux at the entrance pupil, before throughput (photons/s/m²); 0:
        the flux of a star of ``magnitude``.
    sodium_thickness_m : float, default 0.0
        FWHM of a Gaussian sodium profile centred on ``lgs_altitude_m`` (m, spot elongation); 0: a
        thin layer, no elongation.
    sodium_heights_m : list of float, default []
        Explicit sodium profile: heights above the telescope (m; replaces ``sodium_thickness_m``).
    sodium_weights : list of float, default []
        Relative weights of ``sodium_heights_m`` (default equal).
    launch_position_m : list of float, default [0.0, 0.0]
        Laser launch position [x, y] in the pupil from its centre (m; elongation points away from
        it).
    remove_tip_tilt : bool, default False
        Subtract the mean x and y slopes over the valid sub-apertures (LGS tip-tilt
        indetermination; take tip-tilt from an NGS sensor). False: the LGS measures tip-tilt
        (ideal case).
    """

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
    return_flux_ph_s_m2: float = param(
        0.0,
        units="photons/s/m²",
        ge=0.0,
        doc="laser guide star return flux at the entrance pupil (before throughput); "
        "0: the flux of a star of `magnitude`",
    )
    sodium_thickness_m: float = param(
        0.0,
        units="m",
        ge=0.0,
        doc="FWHM of a Gaussian sodium profile centred on lgs_altitude_m "
        "(spot elongation); 0: a thin layer, no elongation",
    )
    sodium_heights_m: list[float] = param(
        default_factory=list,
        units="m",
        max_len=4096,
        doc="explicit sodium profile: heights above the telescope (replaces sodium_thickness_m)",
    )
    sodium_weights: list[float] = param(
        default_factory=list, units="", max_len=4096, doc="relative weights of sodium_heights_m (default equal)"
    )
    launch_position_m: list[float] = param(
        default_factory=lambda: [0.0, 0.0],
        units="m",
        min_len=2,
        max_len=2,
        doc="laser launch position [x, y] in the pupil from its centre (elongation points away from it)",
    )
    remove_tip_tilt: bool = param(
        False,
        doc="subtract the mean x and y slopes over the valid sub-apertures "
        "(LGS tip-tilt indetermination; take tip-tilt from an NGS sensor). "
        "False: the LGS measures tip-tilt (ideal case)",
    )

    def validate(self):
        """Check the parameters together (what a single field's range cannot say).

        Raises
        ------
        ParamError
            When the sub-apertures do not tile the pupil, an elongating profile has no
            ``lgs_altitude_m`` > 0, the sodium weights do not match the heights or are negative or
            all 0, a height is ≤ 0, or a Gaussian profile reaches the ground at ±4σ.
        """
        if self.pupil_pixels % self.n_subaps:
            raise ParamError(
                f"n_subaps: {self.n_subaps} sub-apertures do not tile the {self.pupil_pixels}-px pupil "
                "(pupil_pixels must be a multiple of n_subaps)"
            )
        elongating = self.sodium_thickness_m > 0 or len(self.sodium_heights_m) > 0
        if elongating and not self.lgs_altitude_m > 0:
            raise ParamError(
                "lgs_altitude_m",
                "expected the sodium mean altitude > 0 (m) when sodium_thickness_m or "
                f"sodium_heights_m is set, got {self.lgs_altitude_m}",
            )
        if self.sodium_weights and len(self.sodium_weights) != len(self.sodium_heights_m):
            raise ParamError(
                "sodium_weights",
                f"expected one weight per height ({len(self.sodium_heights_m)}), got {len(self.sodium_weights)}",
            )
        if any(not h > 0 for h in self.sodium_heights_m):
            raise ParamError("sodium_heights_m", f"expected heights > 0 (m), got {self.sodium_heights_m}")
        if self.sodium_weights and (any(w < 0 for w in self.sodium_weights) or not sum(self.sodium_weights) > 0):
            raise ParamError("sodium_weights", f"expected weights ≥ 0, not all 0, got {self.sodium_weights}")
        if (
            self.sodium_thickness_m > 0
            and not self.sodium_heights_m
            and not 4.0 * self.sodium_thickness_m / 2.3548 < self.lgs_altitude_m
        ):
            raise ParamError(
                "sodium_thickness_m",
                f"expected a profile that stays above the ground at ±4σ "
                f"(< {self.lgs_altitude_m * 2.3548 / 4:.0f} m FWHM), got {self.sodium_thickness_m}",
            )

    @property
    def source_altitude_m(self) -> float:
        """Guide-star altitude in metres: ``lgs_altitude_m``, or inf for a natural guide star."""
        return self.lgs_altitude_m if self.lgs_altitude_m > 0 else math.inf

    def pupil(self) -> np.ndarray:
        """Make the telescope pupil (:func:`aosim.optics.pupil.make_pupil`).

        Returns
        -------
        ndarray of float32, shape (pupil_pixels, pupil_pixels)
            Binary transmission.
        """
        return make_pupil(self.pupil_pixels, self.telescope_diameter_m, self.obstruction_ratio)

    def integration_time(self, dt_s: float) -> float:
        """Return the exposure of one frame: ``integration_time_s``, or the run's step ``dt_s`` if 0.

        Parameters
        ----------
        dt_s : float
            The run's time step (s).

        Returns
        -------
        float
            Exposure (s).
        """
        return self.integration_time_s or dt_s

    def star_flux(self, dt_s: float) -> float:
        """Return the photons per frame collected by a fully illuminated sub-aperture.

        ``return_flux_ph_s_m2`` · τ · t · d² when a return flux is given (a laser guide star), else
        :func:`star_photons` of ``magnitude``.

        Parameters
        ----------
        dt_s : float
            The run's time step (s): the exposure when ``integration_time_s`` is 0.

        Returns
        -------
        float
            Photons (photo-electrons) per frame.
        """
        area = (self.telescope_diameter_m / self.n_subaps) ** 2
        if self.return_flux_ph_s_m2 > 0:
            return float(self.return_flux_ph_s_m2) * self.throughput * self.integration_time(dt_s) * area
        return star_photons(self.magnitude, self.zero_point_ph_s_m2, self.integration_time(dt_s), area, self.throughput)

    def sodium_column(self) -> SodiumColumn | None:
        """Return the sodium column of a laser guide star with a thick or explicit sodium profile.

        Returns
        -------
        aosim.optics.lgs.SodiumColumn or None
            The column (spot elongation), or None without a sodium profile.
        """
        if not (self.sodium_thickness_m > 0 or self.sodium_heights_m):
            return None
        return SodiumColumn(
            self.lgs_altitude_m,
            self.sodium_thickness_m,
            self.sodium_heights_m,
            self.sodium_weights,
            self.launch_position_m,
        )


def slopes_meta(params: ShackHartmannParams, owner: str) -> SlopesMeta:
    """Return the slope contract of a sensor with ``params``.

    Parameters
    ----------
    params : ShackHartmannParams
        The sensor's parameters; all but the noise-only ones (and the LGS ones at their defaults)
        enter the calibration key.
    owner : str
        The stage class's dotted name; it enters the calibration key, so two implementations never
        share an interaction matrix.

    Returns
    -------
    aosim.ports.SlopesMeta
        n_subaps, sub-aperture pitch (m), n_valid, the valid mask and the calibration key.

    Raises
    ------
    ParamError
        When no sub-aperture is lit enough.
    """
    valid, _ = valid_subapertures(params.pupil(), params.n_subaps, params.valid_threshold)
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise ParamError("valid_threshold: no sub-aperture is lit enough")
    key_params = {
        k: v
        for k, v in to_plain(params).items()
        if k not in NOISE_ONLY and not (k in LGS_DEFAULTS and v == LGS_DEFAULTS[k])
    }
    return SlopesMeta(
        n_subaps=params.n_subaps,
        subap_pitch_m=params.telescope_diameter_m / params.n_subaps,
        n_valid=n_valid,
        valid=valid,
        calibration_key=content_key([owner, key_params]),
    )


#: the ports of every Shack-Hartmann stage: layer stacks in; slopes, and the spot mosaic for viewers, out
INPUTS = {"layers": In(many=True, default=("atmos.layers", "dm.surface@1"))}
OUTPUTS = {"slopes": Out(units="rad"), "spots": Out(units="e-", every=10)}
#: parameters a control client may change while the loop runs (photometry and noise only)
LIVE_PARAMS = ("noise", "magnitude", "read_noise_e", "throughput")


def port_specs(
    params: ShackHartmannParams, input_specs: dict, owner: str, key_variant: str | None = None
) -> dict[str, PortSpec]:
    """Return the PortSpecs of :data:`OUTPUTS`.

    Checks that the line of sight stays inside every layer window of ``input_specs["layers"]``
    (and, with a sodium profile, that the line images do not wrap).

    Parameters
    ----------
    params : ShackHartmannParams
        The sensor's parameters.
    input_specs : dict
        The stage's input specs; ``"layers"`` holds the layer stacks' PortSpecs.
    owner : str
        The stage class's dotted name (enters the calibration key).
    key_variant : str, optional
        E.g. the device an "auto" choice resolved to; refines the calibration key, so interaction
        matrices of variants are not mixed.

    Returns
    -------
    dict of str to PortSpec
        ``slopes`` float32 (2·n_valid,) rad with :class:`SlopesMeta`, ``spots`` float32
        (n_subaps·P, n_subaps·P) e⁻ with :class:`ImageMeta`.

    Raises
    ------
    ParamError
        When the footprint leaves a layer window, the line images wrap, or no sub-aperture is lit
        enough.
    """
    pixel = params.telescope_diameter_m / params.pupil_pixels
    check_footprint(
        input_specs.get("layers"),
        params.position_arcsec,
        params.pupil_pixels,
        pixel,
        "guide star",
        params.source_altitude_m,
    )
    column = params.sodium_column()
    if column is not None:
        check_elongation(params, column)
    slopes = slopes_meta(params, owner)
    if key_variant is not None:
        slopes = dataclasses.replace(slopes, calibration_key=content_key(f"{slopes.calibration_key}/{key_variant}"))
    side = params.n_subaps * params.pixels_per_subap
    return {
        "slopes": PortSpec((2 * slopes.n_valid,), "float32", "rad", slopes.to_meta()),
        "spots": PortSpec((side, side), "float32", "e-", ImageMeta().to_meta()),
    }


def check_elongation(params: ShackHartmannParams, column: SodiumColumn) -> None:
    """Check that the sodium line images of the valid sub-apertures do not wrap round the spot field.

    Cheap (geometry only), so a manifest fails before any process starts
    (:func:`aosim.optics.lgs.period_problem`).

    Parameters
    ----------
    params : ShackHartmannParams
        The sensor's parameters.
    column : aosim.optics.lgs.SodiumColumn
        Its sodium column.

    Raises
    ------
    ParamError
        Naming ``phase_oversampling``, when the line images would wrap round the periodic spot
        field.
    """
    valid, _ = valid_subapertures(params.pupil(), params.n_subaps, params.valid_threshold)
    d = params.telescope_diameter_m / params.n_subaps
    centres = (np.argwhere(valid)[:, ::-1] + 0.5 - params.n_subaps / 2.0) * d
    off, w = column.offsets(centres, params.wavelength_m / (4.0 * d))
    pixel = params.telescope_diameter_m / params.pupil_pixels
    u = params.phase_oversampling
    problem = period_problem(
        off,
        w,
        params.wavelength_m,
        d,
        params.pixels_per_subap * params.pixel_scale_arcsec * ARCSEC,
        params.wavelength_m * u / pixel,
        u,
    )
    if problem:
        raise ParamError(problem)


def shard_rows(params: ShackHartmannParams, count: int) -> list[tuple[int, int]]:
    """Return the rows of sub-apertures of each of ``count`` shards of a sensor with ``params``.

    Parameters
    ----------
    params : ShackHartmannParams
        The sensor's parameters.
    count : int
        Number of shards, 1 … :func:`lit_rows`.

    Returns
    -------
    list of (int, int)
        (r0, r1) per shard: contiguous bands of about equal numbers of valid sub-apertures
        (:func:`aosim.optics.subapertures.row_shards`).
    """
    valid, _ = valid_subapertures(params.pupil(), params.n_subaps, params.valid_threshold)
    return row_shards(valid, count)


def lit_rows(params: ShackHartmannParams) -> int:
    """Count the rows of sub-apertures that hold a valid one: the most shards a sensor splits into.

    Parameters
    ----------
    params : ShackHartmannParams
        The sensor's parameters.

    Returns
    -------
    int
        Number of rows holding a valid sub-aperture.
    """
    valid, _ = valid_subapertures(params.pupil(), params.n_subaps, params.valid_threshold)
    return int(valid.any(axis=1).sum())


class ShackHartmannParts:
    """The parts of one sensor built from its parameters, with the buffers of its line of sight.

    Parameters
    ----------
    params : ShackHartmannParams
        The sensor's parameters.
    dt_s : float
        The run's time step (s): the exposure when ``integration_time_s`` is 0.
    rows : tuple of (int, int), optional
        Model only the sub-apertures of rows r0 … r1 − 1 (a shard of the sensor, see
        :func:`shard_rows`); ``slopes`` then holds their part, bit for bit that of the whole sensor.

    Attributes
    ----------
    pixel_m : float
        Pupil pixel scale (m).
    pupil : ndarray, shape (pupil_pixels, pupil_pixels)
        Transmission.
    sensor : ShackHartmann
        Lenslets and spots (and the software centroider).
    detector : Detector
        Noise model (e⁻).
    flux : float
        Photons per frame of a full sub-aperture.
    direction : ndarray, shape (2,)
        Guide-star direction [x, y] (rad).
    slopes : ndarray of float32, shape (2·n_valid,)
        The stage's output buffer.
    """

    def __init__(self, params: ShackHartmannParams, dt_s: float, rows: tuple[int, int] | None = None):
        p = params
        self.params, self.dt_s = p, dt_s
        self.pixel_m = p.telescope_diameter_m / p.pupil_pixels
        self.pupil = p.pupil()
        self.sensor = ShackHartmann(
            self.pupil,
            self.pixel_m,
            p.n_subaps,
            p.wavelength_m,
            p.pixel_scale_arcsec * ARCSEC,
            p.pixels_per_subap,
            p.valid_threshold,
            centroider=p.centroider,
            threshold=p.threshold,
            weights_fwhm_px=p.weights_fwhm_px or None,
            phase_oversampling=p.phase_oversampling,
            elongation=p.sodium_column(),
            remove_tip_tilt=p.remove_tip_tilt,
            rows=rows,
        )
        t = p.integration_time(dt_s)
        area = (p.telescope_diameter_m / p.n_subaps) ** 2
        self.flux = p.star_flux(dt_s)
        sky = (
            sky_photons_per_pixel(
                p.pixel_scale_arcsec, t, area, p.throughput, sky_ph_s_m2_arcsec2=p.sky_ph_s_m2_arcsec2
            )
            if p.sky_ph_s_m2_arcsec2
            else 0.0
        )
        self.detector = Detector(
            read_noise_e=p.read_noise_e,
            background_e_per_px=sky,
            gain_e_per_adu=p.gain_e_per_adu or None,
            bits=p.bits or None,
            bias_adu=100.0 if p.gain_e_per_adu else 0.0,
        )
        self.direction = np.array(p.position_arcsec, dtype=float) * ARCSEC
        self._opd = np.zeros((p.pupil_pixels, p.pupil_pixels), np.float32)
        self._scratch = np.zeros_like(self._opd)
        self.slopes = np.zeros(2 * self.sensor.n_valid, np.float32)
        # a band of rows needs the OPD of its pupil rows only (± 1 for the oversampling's interpolation)
        per = p.pupil_pixels // p.n_subaps
        self._opd_rows = None if rows is None else (rows[0] * per - 1, rows[1] * per + 1)

    def path_opd(self, layers) -> np.ndarray:
        """Return the pupil OPD towards the guide star through the layer frames ``layers``.

        A band of ``rows`` computes only its pupil rows (± 1), the others stay 0.

        Parameters
        ----------
        layers : list of InputFrame or None
            Layer frames (atmosphere, DM surfaces); None entries are skipped.

        Returns
        -------
        ndarray of float32, shape (pupil_pixels, pupil_pixels)
            OPD (m), a buffer overwritten by the next call.
        """
        p = self.params
        return sum_stacks(
            [stack_of(f) for f in layers],
            self.pixel_m,
            self.direction,
            p.pupil_pixels,
            self._opd,
            self._scratch,
            p.source_altitude_m,
            rows=self._opd_rows,
        )

    def noise_changed(self) -> None:
        """After a live change of a noise parameter: the flux and the detector's read noise follow."""
        self.flux = self.params.star_flux(self.dt_s)
        self.detector.read_noise_e = self.params.read_noise_e
