"""Typed port contracts: what the static metadata of each kind of output says, written once.

A stage's ``output_specs`` declares, for every output, a :class:`aosim.PortSpec` whose ``meta`` dict
is known before the run; consumers read it from their input specs (``ctx.input_specs``) and from the
``meta`` of every :class:`~aosim.stage.InputFrame`. Those dicts travel as msgpack (to other processes
and to viewers), so they stay plain dicts on the wire; the dataclasses here are how stages *produce*
(``to_meta``) and *read* (``from_meta``) them, so that each key, its unit and its meaning are defined in
one place. The wire keys and their order are those the stages wrote before these types existed: a
frame does not change.

Contracts (``kind`` on the wire)

======================  ===============  ==================================  =======================
contract                kind             produced by                         read by
======================  ===============  ==================================  =======================
:class:`SlopesMeta`     ``slopes``       wfs, fpga_bridge (``slopes``)        recon, viewer
:class:`DMStateMeta`    ``dm_state``     dm (``state``)                       recon, viewer
:class:`CommandsMeta`   ``commands``     recon (``commands``)                 dm, viewer
:class:`ImageMeta`      ``image``/``psf``  wfs (``spots``), science (``psf``)    viewer
:class:`StrehlMeta`     ``strehl``       science (``strehl``)                 viewer
======================  ===============  ==================================  =======================

The atmosphere's and the DM surface's layer metadata (``heights_m``, ``offsets_px``) are the layer
contract of :mod:`aosim.optics.propagation`, not described here.

:func:`content_key` is the one hash used for cache and calibration keys (``calibration_key`` of the
slopes and DM state, the reconstructor's interaction-matrix cache key).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any, cast

import numpy as np

from aosim.errors import AosimError


def content_key(content: Any, length: int = 16) -> str:
    """Return the hex digest of SHA-256 over ``content``, cut to ``length`` characters.

    Two contents give the same key exactly when they are equal, whatever process or machine
    computes it: use it for every key that names cached or calibrated results.

    Parameters
    ----------
    content : Any
        A string is hashed as its UTF-8 bytes (a key refined by a suffix, e.g.
        ``f"{key}/{variant}"``); anything else as its canonical JSON (keys sorted; values JSON
        cannot write are written with ``str``).
    length : int, default 16
        Number of hex characters kept.

    Returns
    -------
    str
        The key, ``length`` lowercase hex characters.
    """
    text = content if isinstance(content, str) else json.dumps(content, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def _mask_to_wire(mask) -> list:
    """Write a bool mask as nested lists of 0/1 (how masks travel)."""
    return np.asarray(mask).astype(int).tolist()


def _mask_from_wire(value) -> np.ndarray | None:
    """Read a mask from the wire (nested lists) as a bool array; None when absent."""
    return np.array(value, dtype=bool) if isinstance(value, list) else None


def _put_optional(meta: dict, **values) -> dict:
    """Add the values that are not None, in the order given."""
    meta.update({k: v for k, v in values.items() if v is not None})
    return meta


def _expect_kind(meta: dict, kind: str, what: str) -> None:
    if meta.get("kind") != kind:
        raise AosimError(f"{what}: expected port metadata of kind {kind!r}, got {meta.get('kind')!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class SlopesMeta:
    """Metadata of a Shack-Hartmann slope vector (``kind = "slopes"``).

    The slope vector is float32 (2·n_valid,), radians of spot motion on sky: [sx of every valid
    sub-aperture, then sy of every valid sub-aperture], valid sub-apertures in row-major order
    (see :mod:`aosim.optics.subapertures`).

    Parameters
    ----------
    n_subaps : int
        Sub-apertures across the pupil (the lenslet grid is n_subaps × n_subaps).
    subap_pitch_m : float
        Sub-aperture side in the pupil plane (m).
    n_valid : int
        Number of valid sub-apertures.
    valid : ndarray of bool, shape (n_subaps, n_subaps), or None
        Valid-sub-aperture mask. None where the sender left it off (view frames keep long lists
        off: a viewer then learns the grid from the spot mosaic).
    calibration_key : str or None
        :func:`content_key` of everything that changes the noiseless response of the sensor (not
        the noise parameters): equal keys mean an interaction matrix may be reused.
    producer : str or None
        The service that publishes the port (set by the runtime, never by the stage).
    """

    KIND = "slopes"
    n_subaps: int
    subap_pitch_m: float
    n_valid: int
    valid: np.ndarray | None = None
    calibration_key: str | None = None
    producer: str | None = None

    def to_meta(self) -> dict:
        """Return the wire dict (keys in the order consumers have always seen).

        Returns
        -------
        dict
            ``kind``, ``n_subaps``, ``subap_pitch_m``, ``valid`` (nested lists of 0/1, if set),
            ``n_valid``, then ``calibration_key`` and ``producer`` if set.
        """
        meta: dict = {"kind": self.KIND, "n_subaps": int(self.n_subaps), "subap_pitch_m": float(self.subap_pitch_m)}
        _put_optional(meta, valid=None if self.valid is None else _mask_to_wire(self.valid))
        meta["n_valid"] = int(self.n_valid)
        return _put_optional(meta, calibration_key=self.calibration_key, producer=self.producer)

    @classmethod
    def from_meta(cls, meta: dict) -> SlopesMeta:
        """Read a wire dict (``valid`` optional; ``n_valid`` taken from it when absent).

        Parameters
        ----------
        meta : dict
            Port metadata of kind ``"slopes"``; missing required keys are read as None.

        Returns
        -------
        SlopesMeta
            The contract.

        Raises
        ------
        AosimError
            When ``meta["kind"]`` is not ``"slopes"``.
        """
        _expect_kind(meta, cls.KIND, "slopes")
        valid = _mask_from_wire(meta.get("valid"))
        n_valid = meta.get("n_valid")
        if n_valid is None and valid is not None:
            n_valid = int(valid.sum())
        # to_meta always writes the required keys; a partial dict (the viewer reads frames as they come)
        # is not refused here but read as None, which the viewer checks for: hence the casts
        return cls(
            n_subaps=cast(int, meta.get("n_subaps")),
            subap_pitch_m=cast(float, meta.get("subap_pitch_m")),
            n_valid=cast(int, n_valid),
            valid=valid,
            calibration_key=meta.get("calibration_key"),
            producer=meta.get("producer"),
        )


@dataclasses.dataclass(frozen=True)
class InfluenceMeta:
    """How a zonal DM's commands become its surface, for a reconstructor that maps phase to commands.

    Parameters
    ----------
    kind : str
        Influence-function model: ``"gaussian"`` (the only one implemented, see
        :class:`services.dm.mirrors.ZonalDM`).
    coupling : float
        Influence at the nearest neighbouring actuator (dimensionless, 0 < c < 1).
    pitch_m : float
        Actuator spacing (m).
    flat_gain : float
        OPD at an interior actuator per unit of a uniform command (m per m): the command's own
        influence plus the crosstalk of every neighbour. A reconstructor that estimates the phase
        at the actuators divides by it so that the loop gain is the one asked.
    """

    kind: str
    coupling: float
    pitch_m: float
    flat_gain: float

    def to_meta(self) -> dict:
        """Return the wire dict.

        Returns
        -------
        dict
            ``kind``, ``coupling``, ``pitch_m``, ``flat_gain``.
        """
        return dataclasses.asdict(self)

    @classmethod
    def from_meta(cls, meta: dict) -> InfluenceMeta:
        """Read a wire dict.

        Parameters
        ----------
        meta : dict
            Holds every field (``kind``, ``coupling``, ``pitch_m``, ``flat_gain``).

        Returns
        -------
        InfluenceMeta
            The influence description.
        """
        return cls(**{f.name: meta[f.name] for f in dataclasses.fields(cls)})


@dataclasses.dataclass(frozen=True, eq=False)
class DMStateMeta:
    """Metadata of a DM's applied commands (``kind = "dm_state"``): the mirror a reconstructor drives.

    The state vector is float32 (n_commands,): metres of OPD per active actuator (zonal), metres rms
    per Zernike mode (modal) or radians (tip-tilt), after stroke clipping.

    Parameters
    ----------
    dm_kind : str
        ``"zonal"``, ``"modal"`` or ``"tiptilt"``.
    n_commands : int
        Length of the command vector.
    altitude_m : float
        Conjugate altitude (m).
    calibration_key : str or None
        :func:`content_key` of the DM's parameters (what changes its response).
    n_actuators : int or None
        Zonal: actuators across (Fried geometry: sub-apertures + 1).
    pitch_m : float or None
        Zonal: actuator spacing (m).
    coupling : float or None
        Zonal: influence at the neighbouring actuator (dimensionless).
    active : ndarray of bool, shape (n_actuators, n_actuators), or None
        Zonal: the actuators that take commands; commands are in their row-major order.
    influence : InfluenceMeta or None
        Zonal: the influence description (never on view frames: not a short value).
    producer : str or None
        The service that publishes the port (set by the runtime).
    """

    KIND = "dm_state"
    dm_kind: str
    n_commands: int
    altitude_m: float
    calibration_key: str | None = None
    n_actuators: int | None = None
    pitch_m: float | None = None
    coupling: float | None = None
    active: np.ndarray | None = None
    influence: InfluenceMeta | None = None
    producer: str | None = None

    def to_meta(self) -> dict:
        """Return the wire dict (keys in the order consumers have always seen).

        Returns
        -------
        dict
            ``kind``, ``dm_kind``, ``n_commands``, ``altitude_m``, ``calibration_key`` if set; for
            a zonal DM ``n_actuators``, ``pitch_m``, ``coupling``, ``active`` (nested lists of 0/1);
            then ``influence`` (a dict) and ``producer`` if set.
        """
        meta: dict = {
            "kind": self.KIND,
            "dm_kind": self.dm_kind,
            "n_commands": int(self.n_commands),
            "altitude_m": self.altitude_m,
        }
        _put_optional(meta, calibration_key=self.calibration_key)
        if self.dm_kind == "zonal":
            meta.update(
                n_actuators=self.n_actuators,
                pitch_m=self.pitch_m,
                coupling=self.coupling,
                active=_mask_to_wire(self.active),
            )
        return _put_optional(
            meta, influence=None if self.influence is None else self.influence.to_meta(), producer=self.producer
        )

    @classmethod
    def from_meta(cls, meta: dict) -> DMStateMeta:
        """Read a wire dict.

        Parameters
        ----------
        meta : dict
            Port metadata of kind ``"dm_state"``; missing required keys are read as None.

        Returns
        -------
        DMStateMeta
            The contract.

        Raises
        ------
        AosimError
            When ``meta["kind"]`` is not ``"dm_state"``.
        """
        _expect_kind(meta, cls.KIND, "dm_state")
        influence = meta.get("influence")
        # required keys read as in SlopesMeta.from_meta: None where a partial dict lacks them
        return cls(
            dm_kind=cast(str, meta.get("dm_kind")),
            n_commands=cast(int, meta.get("n_commands")),
            altitude_m=cast(float, meta.get("altitude_m")),
            calibration_key=meta.get("calibration_key"),
            n_actuators=meta.get("n_actuators"),
            pitch_m=meta.get("pitch_m"),
            coupling=meta.get("coupling"),
            active=_mask_from_wire(meta.get("active")),
            influence=InfluenceMeta.from_meta(influence) if isinstance(influence, dict) else None,
            producer=meta.get("producer"),
        )


@dataclasses.dataclass(frozen=True)
class CommandsMeta:
    """Metadata of a reconstructor's command vector (``kind = "commands"``).

    Parameters
    ----------
    slices : dict[str, tuple[int, int]]
        For each driven DM (service name), the half-open range [start, stop) of its commands in
        the concatenated vector (units: each DM's own command units).
    """

    KIND = "commands"
    slices: dict[str, tuple[int, int]]

    def to_meta(self) -> dict:
        """Return the wire dict.

        Returns
        -------
        dict
            ``kind`` and ``slices`` (service name to ``[start, stop]``).
        """
        return {"kind": self.KIND, "slices": {name: [int(a), int(b)] for name, (a, b) in self.slices.items()}}

    @classmethod
    def from_meta(cls, meta: dict) -> CommandsMeta:
        """Read a wire dict.

        Parameters
        ----------
        meta : dict
            Port metadata; ``slices`` may be absent (no slices).

        Returns
        -------
        CommandsMeta
            The contract.
        """
        # a source other than a reconstructor (a test, a replay) may send bare commands: no slices
        return cls(slices={name: (int(a), int(b)) for name, (a, b) in (meta.get("slices") or {}).items()})


@dataclasses.dataclass(frozen=True)
class ImageMeta:
    """Metadata of an image output.

    Parameters
    ----------
    kind : str
        ``"image"``: a detector frame, float32 (H, W) (the WFS spot mosaic, e⁻, row = y);
        ``"psf"``: a cube float32 (T, N, N) of PSFs, one per target, each of sum 1.
    targets : tuple[str, ...] or None
        ``"psf"``: the target names, in the order of the cube's first axis.
    """

    kind: str = "image"
    targets: tuple[str, ...] | None = None

    def to_meta(self) -> dict:
        """Return the wire dict.

        Returns
        -------
        dict
            ``kind``, and ``targets`` (a list) if set.
        """
        meta: dict = {"kind": self.kind}
        if self.targets is not None:
            meta["targets"] = list(self.targets)
        return meta

    @classmethod
    def from_meta(cls, meta: dict) -> ImageMeta:
        """Read a wire dict.

        Parameters
        ----------
        meta : dict
            Port metadata; ``kind`` defaults to ``"image"``, ``targets`` may be absent.

        Returns
        -------
        ImageMeta
            The contract.
        """
        targets = meta.get("targets")
        return cls(kind=meta.get("kind", "image"), targets=tuple(targets) if isinstance(targets, list) else None)


@dataclasses.dataclass(frozen=True)
class StrehlMeta:
    """Metadata of the instantaneous Strehl ratios, float32 (T,) dimensionless (``kind = "strehl"``).

    Parameters
    ----------
    targets : tuple[str, ...]
        Target names, in the order of the vector.
    """

    KIND = "strehl"
    targets: tuple[str, ...]

    def to_meta(self) -> dict:
        """Return the wire dict.

        Returns
        -------
        dict
            ``kind`` and ``targets`` (a list).
        """
        return {"kind": self.KIND, "targets": list(self.targets)}

    @classmethod
    def from_meta(cls, meta: dict) -> StrehlMeta:
        """Read a wire dict.

        Parameters
        ----------
        meta : dict
            Port metadata; ``targets`` may be absent (no targets).

        Returns
        -------
        StrehlMeta
            The contract.
        """
        return cls(targets=tuple(meta.get("targets") or ()))
