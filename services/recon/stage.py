"""Reconstructor / controller service: slopes of any number of WFSs -> commands of any number of DMs.

The methods:

- ``mvm``: an interaction matrix D (slopes per unit command, all WFSs × all DMs) measured by push-pull
  **through the running services** in a calibration phase before the loop (atmosphere off, noise off,
  the same WFS implementation the loop uses), cached on disk under a key of every parameter that affects
  it; control matrix by truncated SVD or Tikhonov.
- ``sor``: successive over-relaxation for the Fried-geometry phase (the paper's ELT reconstructor; no
  interaction matrix), warm-started; one WFS and one zonal Fried DM.
- ``sparse_ls``: sparse least squares on the Fried gradient operator (factorised once, or CG); scales to
  256 × 256 sub-apertures without a dense matrix.

Control law: leaky integrator c_k = (1 − leak) c_{k−1} − gain · Δ_k with Δ_k = R s_k (+ ``delay_frames``
of pure delay). Loop timing: the slopes measured at frame k give the commands of frame k, which the DM
publishes at frame k; the WFS and the science camera see that surface at frame k + 1 (their DM inputs
carry delay 1): one frame of loop delay in all, plus ``delay_frames``.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from aosim.errors import ParamError
from aosim.ports import CommandsMeta, DMStateMeta, SlopesMeta, content_key
from aosim.compose.params import param
from aosim.stage import In, InputFrame, Out, Output, PortSpec, Stage
from .controller import Integrator
from .ftr import FTRReconstructor
from .geometry import active_corner_mask
from .matrices import control_matrix_tikhonov, control_matrix_tsvd
from .sor import SORReconstructor
from .sparse_ls import SparseLSReconstructor

_T = TypeVar("_T")


def _required(value: _T | None, port: str, field: str) -> _T:
    """Return a metadata field the reconstructor needs, or raise naming the input and the field."""
    if value is None:
        raise ParamError(f"{port}: the input's metadata has no {field!r}")
    return value


@dataclasses.dataclass
class ReconParams:
    """Parameters of the reconstructor service (manifest keys).

    Parameters
    ----------
    method : {"mvm", "sor", "sparse_ls", "ftr"}, default "mvm"
        Reconstruction: measured interaction matrix, SOR, sparse least squares or Fourier transform.
    inversion : {"tsvd", "tikhonov"}, default "tsvd"
        mvm: how the control matrix is made.
    rcond : float, default 0.05
        tsvd: drop singular values below rcond × s_max (0.05 drops piston and the waffle-like modes a
        Fried SH hardly sees); 0: plain least squares (the pseudo-inverse, only the numerically null
        singular values dropped, as numpy.linalg.pinv). In [0, 1).
    tikhonov_alpha : float, default 1e-2
        tikhonov: α relative to s_max (dimensionless, > 0).
    gain : float, default 0.5
        Integrator gain in [0, 2), dimensionless; 0: open loop (commands stay 0).
    leak : float, default 0.0
        Integrator leak per frame, in [0, 1).
    delay_frames : int, default 0
        Extra pure delay in frames on top of the loop's one frame (0–100).
    poke_amplitude : float, default 5e-8
        Push-pull amplitude in command units (m; rad for tip-tilt).
    poke_spacing : int, default 0
        Zonal: 0 pokes one actuator at a time; N >= 4 pokes every N-th actuator at once and keeps
        slopes within N/2 sub-apertures.
    imat_cache : bool, default True
        Reuse a measured interaction matrix when nothing that affects it changed.
    cache_dir : str, default ""
        Cache directory; empty: $AOSIM_CACHE or ~/.cache/aosim.
    sor_iterations : int, default 10
        sor: sweeps per frame (warm-started).
    sor_omega : float, default 0.0
        sor: over-relaxation factor in [0, 2); 0 = automatic.
    sparse_penalty : {"none", "waffle", "laplacian"}, default "none"
        sparse_ls: regularisation penalty.
    sparse_eps : float, default 0.0
        sparse_ls: dimensionless penalty weight (≥ 0).
    ftr_refine : int, default 0
        ftr: refinement steps φ += FTR(s − Gφ) per frame (0: plain Fourier filter; at most 50).
    """

    method: str = param("mvm", choices=("mvm", "sor", "sparse_ls", "ftr"))
    inversion: str = param("tsvd", choices=("tsvd", "tikhonov"), doc="mvm: control matrix")
    rcond: float = param(
        0.05,
        ge=0.0,
        lt=1.0,
        doc="tsvd: drop singular values below rcond × s_max "
        "(0.05 drops piston and the waffle-like modes a Fried SH hardly "
        "sees); 0: plain least squares (the pseudo-inverse, only the "
        "numerically null singular values dropped, as numpy.linalg.pinv)",
    )
    tikhonov_alpha: float = param(1e-2, gt=0.0, doc="tikhonov: α relative to s_max")
    gain: float = param(0.5, ge=0.0, lt=2.0, doc="integrator gain; 0: open loop (commands stay 0)")
    leak: float = param(0.0, ge=0.0, lt=1.0)
    delay_frames: int = param(0, ge=0, le=100, doc="extra pure delay on top of the loop's one frame")
    poke_amplitude: float = param(5e-8, gt=0.0, units="command units (m; rad for tip-tilt)")
    poke_spacing: int = param(
        0,
        ge=0,
        doc="zonal: 0 pokes one actuator at a time; N >= 4 pokes every N-th "
        "actuator at once and keeps slopes within N/2 sub-apertures",
    )
    imat_cache: bool = param(True, doc="reuse a measured interaction matrix when nothing that affects it changed")
    cache_dir: str = param("", doc="default $AOSIM_CACHE or ~/.cache/aosim")
    sor_iterations: int = param(10, gt=0, doc="sor: sweeps per frame (warm-started)")
    sor_omega: float = param(0.0, ge=0.0, lt=2.0, doc="sor: 0 = automatic")
    sparse_penalty: str = param("none", choices=("none", "waffle", "laplacian"))
    sparse_eps: float = param(0.0, ge=0.0)
    ftr_refine: int = param(
        0, ge=0, le=50, doc="ftr: refinement steps φ += FTR(s − Gφ) per frame (0: plain Fourier filter)"
    )

    def validate(self):
        """Check the combinations the field constraints cannot express.

        Raises
        ------
        ParamError
            If ``poke_spacing`` is 1, 2 or 3 (it would mix neighbouring responses).
        """
        if self.poke_spacing and self.poke_spacing < 4:
            raise ParamError(f"poke_spacing: {self.poke_spacing} would mix neighbouring responses; use 0 or >= 4")


def cache_dir(p: ReconParams) -> Path:
    """Return the directory of the interaction-matrix cache.

    Parameters
    ----------
    p : ReconParams
        The service's parameters (``cache_dir``).

    Returns
    -------
    Path
        ``p.cache_dir``, else $AOSIM_CACHE, else ~/.cache/aosim.
    """
    return Path(p.cache_dir or os.environ.get("AOSIM_CACHE") or Path.home() / ".cache" / "aosim")


def calibration_key(p: ReconParams, slope_specs, dm_specs) -> str:
    """Return the cache key of an interaction matrix: a hash of everything that affects it.

    Parameters
    ----------
    p : ReconParams
        The service's parameters (``poke_amplitude``, ``poke_spacing``).
    slope_specs : list of PortSpec
        Specs of the slope inputs, one per WFS.
    dm_specs : list of PortSpec
        Specs of the DM state inputs, one per DM.

    Returns
    -------
    str
        A 24-character content key.
    """
    parts: list[list[Any]] = [[SlopesMeta.from_meta(s.meta).calibration_key, list(s.shape)] for s in slope_specs]
    parts += [[DMStateMeta.from_meta(s.meta).calibration_key, list(s.shape)] for s in dm_specs]
    parts.append([p.poke_amplitude, p.poke_spacing, "push-pull-v1"])
    return content_key(parts, length=24)


def poke_patterns(p: ReconParams, dm_specs) -> list[np.ndarray]:
    """Return the lists of command indices poked together (over the concatenated command vector).

    Parameters
    ----------
    p : ReconParams
        The service's parameters (``poke_spacing``).
    dm_specs : list of PortSpec
        Specs of the DM state inputs, one per DM, in command-vector order.

    Returns
    -------
    list of ndarray of int
        One array of command indices per push-pull pattern.
    """
    patterns, offset = [], 0
    for spec in dm_specs:
        dm, n = DMStateMeta.from_meta(spec.meta), spec.shape[0]
        if p.poke_spacing and dm.dm_kind == "zonal":
            rows, cols = np.nonzero(_required(dm.active, "dm_state", "active"))
            s = p.poke_spacing
            for a in range(s):
                for b in range(s):
                    sel = np.flatnonzero((rows % s == a) & (cols % s == b))
                    if sel.size:
                        patterns.append(offset + sel)
        else:
            patterns += [np.array([offset + i]) for i in range(n)]
        offset += n
    return patterns


class Reconstructor(Stage):
    """Interaction-matrix (TSVD/Tikhonov), SOR or sparse least-squares reconstruction + integrator.

    Parameters
    ----------
    name : str
        The service's name in the manifest.
    params : ReconParams
        The service's parameters.
    run : RunInfo
        Run-wide settings.
    """

    inputs = {
        "slopes": In(many=True, default=("wfs.slopes",)),
        "dm_state": In(many=True, default=("dm.state@1",), doc="geometry of the driven DMs"),
    }
    outputs = {"commands": Out(units="m")}
    Params = ReconParams

    @classmethod
    def _specs(cls, input_specs):
        slopes = input_specs.get("slopes") or []
        dms = input_specs.get("dm_state") or []
        if not slopes or any(s is None for s in slopes):
            raise ParamError("slopes: at least one WFS slope input is needed")
        if not dms or any(s is None for s in dms):
            raise ParamError("dm_state: the state output of every driven DM is needed (e.g. dm.state@1)")
        return slopes, dms

    @classmethod
    def output_specs(cls, params, run, input_specs):
        slopes, dms = cls._specs(input_specs)
        slices, offset = {}, 0
        for s in dms:
            slices[_required(DMStateMeta.from_meta(s.meta).producer, "dm_state", "producer")] = (
                offset,
                offset + s.shape[0],
            )
            offset += s.shape[0]
        if params.method in ("sor", "sparse_ls", "ftr"):
            if len(slopes) != 1 or len(dms) != 1 or DMStateMeta.from_meta(dms[0].meta).dm_kind != "zonal":
                raise ParamError(f"method: {params.method} reconstructs one WFS onto one zonal Fried DM")
            corners = active_corner_mask(_required(SlopesMeta.from_meta(slopes[0].meta).valid, "slopes", "valid"))
            active = _required(DMStateMeta.from_meta(dms[0].meta).active, "dm_state", "active")
            if corners.shape != active.shape or not np.array_equal(corners, active):
                raise ParamError(
                    f"method: {params.method} needs the DM's active actuators at the corners of the "
                    "valid sub-apertures (DM active = 'valid_subaps', same n_subaps + 1 and threshold)"
                )
        return {"commands": PortSpec((offset,), "float32", "m", CommandsMeta(slices).to_meta())}

    @classmethod
    def calibration_iterations(cls, params, run, input_specs):
        if params.method != "mvm":
            return 0
        slopes, dms = cls._specs(input_specs)
        key = calibration_key(params, slopes, dms)
        if params.imat_cache and (cache_dir(params) / f"imat-{key}.npz").exists():
            return 0
        return 2 * len(poke_patterns(params, dms)) + 1

    def setup(self, ctx):
        p = self.params
        self.slope_specs, self.dm_specs = self._specs(ctx.input_specs)
        self.n_slopes = sum(s.shape[0] for s in self.slope_specs)
        self.n_commands = sum(s.shape[0] for s in self.dm_specs)
        self.slopes = np.zeros(self.n_slopes, np.float64)
        self.commands = np.zeros(self.n_commands, np.float32)
        self.C = self.run.calibration_iterations
        self.key = calibration_key(p, self.slope_specs, self.dm_specs)
        self.cache_file = cache_dir(p) / f"imat-{self.key}.npz"
        self.report = {"method": p.method, "n_slopes": self.n_slopes, "n_commands": self.n_commands}
        self.R = None
        self.solver: SORReconstructor | FTRReconstructor | SparseLSReconstructor | None = None
        if p.method == "mvm":
            self.patterns = poke_patterns(p, self.dm_specs)
            if self.C == 0:
                with np.load(self.cache_file) as f:
                    self._set_imat(f["D"])
                self.report["interaction_matrix"] = "cache"
            else:
                self.D = np.zeros((self.n_slopes, self.n_commands))
                self.push = np.zeros(self.n_slopes)
                self._windows = self._slope_windows() if p.poke_spacing else None
                self.report["interaction_matrix"] = f"measured in {self.C} iterations ({len(self.patterns)} patterns)"
        else:
            wfs = SlopesMeta.from_meta(self.slope_specs[0].meta)
            valid, d = _required(wfs.valid, "slopes", "valid"), wfs.subap_pitch_m
            if p.method == "sor":
                # warm start scaled by (1 − gain): the next error is what the integrator left
                # (stable from one sweep; derived for no extra delay, plain warm start otherwise)
                self.solver = SORReconstructor(
                    valid,
                    d,
                    omega=p.sor_omega or None,
                    n_iter=p.sor_iterations,
                    warm_scale=(1.0 - p.gain) if p.delay_frames == 0 else 1.0,
                )
            elif p.method == "ftr":
                self.solver = FTRReconstructor(valid, d, n_refine=p.ftr_refine)
            else:
                self.solver = SparseLSReconstructor(
                    valid, d, penalty=None if p.sparse_penalty == "none" else p.sparse_penalty, eps=p.sparse_eps
                )
            # the solver estimates the phase at the actuators; a flat command c makes flat_gain · c
            # there (the DM's own influence description): divide so the loop gain is what was asked
            influence = _required(DMStateMeta.from_meta(self.dm_specs[0].meta).influence, "dm_state", "influence")
            self.phase_to_command = 1.0 / influence.flat_gain
        self.integrator = Integrator(self.n_commands, p.gain, p.leak, p.delay_frames)

    def _slope_windows(self):
        """Sub-aperture centres of every WFS (sub-aperture units), to give each poked actuator its slopes."""
        owner = []
        offset_s = 0
        for s in self.slope_specs:
            vi = np.argwhere(_required(SlopesMeta.from_meta(s.meta).valid, "slopes", "valid"))  # (n_valid, 2) [i, j]
            centres = vi + 0.5  # in sub-aperture units
            owner.append((offset_s, centres))
            offset_s += s.shape[0]
        return owner

    def _actuator_position(self, index):
        offset = 0
        for spec in self.dm_specs:
            n = spec.shape[0]
            if index < offset + n:
                a, b = np.argwhere(_required(DMStateMeta.from_meta(spec.meta).active, "dm_state", "active"))[
                    index - offset
                ]
                return np.array([a, b], dtype=float)  # corner (a, b) in sub-aperture units
            offset += n
        raise IndexError(index)

    def _record(self, pattern_index, slopes):
        pattern = self.patterns[pattern_index // 2]
        if pattern_index % 2 == 0:
            self.push[...] = slopes
            return
        response = (self.push - slopes) / (2 * self.params.poke_amplitude)
        if len(pattern) == 1:
            self.D[:, pattern[0]] = response
            return
        radius = self.params.poke_spacing / 2
        windows = self._windows
        assert windows is not None  # patterns of several actuators come only with poke_spacing, which set them
        for act in pattern:
            pos = self._actuator_position(act)
            for offset_s, centres in windows:
                n = centres.shape[0]
                near = np.max(np.abs(centres - pos), axis=1) <= radius
                self.D[offset_s : offset_s + n, act] = np.where(near, response[offset_s : offset_s + n], 0.0)
                self.D[offset_s + n : offset_s + 2 * n, act] = np.where(
                    near, response[offset_s + n : offset_s + 2 * n], 0.0
                )

    def _set_imat(self, D):
        p = self.params
        self.D = D
        if p.inversion == "tsvd":
            self.R, kept = control_matrix_tsvd(D, rcond=p.rcond or None)
            self.report["modes_kept"] = int(kept)
        else:
            self.R = control_matrix_tikhonov(D, p.tikhonov_alpha)
        sv = np.linalg.svd(D, compute_uv=False)
        self.report["singular_values_max_min"] = [float(sv[0]), float(sv[-1])]
        self.R = np.ascontiguousarray(self.R, dtype=np.float32)

    def _save_imat(self):
        if not self.params.imat_cache:
            return
        self.cache_file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.cache_file.parent, suffix=".npz")
        os.close(fd)
        np.savez(tmp, D=self.D, key=self.key)
        os.replace(tmp, self.cache_file)

    def _gather(self, slopes):
        offset = 0
        for frame in slopes:
            n = frame.array.shape[0]
            self.slopes[offset : offset + n] = frame.array
            offset += n
        return self.slopes

    def _out(self) -> dict[str, np.ndarray | Output]:
        return {"commands": Output(self.commands)}

    def step(self, k: int, slopes: list[InputFrame], dm_state: list[InputFrame]) -> dict[str, np.ndarray | Output]:
        s = self._gather(slopes)
        if k < self.C:  # calibration: push-pull pattern k, slopes of pattern k − 1
            if k >= 1:
                self._record(k - 1, s)
            self.commands[...] = 0.0
            if k < 2 * len(self.patterns):
                sign = 1.0 if k % 2 == 0 else -1.0
                self.commands[self.patterns[k // 2]] = sign * self.params.poke_amplitude
            if k == self.C - 1:
                self._set_imat(self.D)
                self._save_imat()
            return self._out()
        if self.R is not None:
            delta = self.R @ s.astype(np.float32)
        else:
            assert self.solver is not None  # R is None after calibration only for the solver methods
            delta = self.solver.reconstruct(s) * self.phase_to_command
        self.commands[...] = self.integrator.step(delta)
        return self._out()

    live_params = ("gain", "leak")

    def control_arrays(self) -> dict:
        """Return the arrays a control client may read and replace between iterations.

        Returns
        -------
        dict of str to ndarray
            ``commands`` (n_commands,) float32 in metres, and ``control_matrix`` R
            (n_commands, n_slopes) float32 in m/rad once made (mvm).
        """
        out = {"commands": self.commands}
        if self.R is not None:
            out["control_matrix"] = self.R
        return out

    def params_changed(self, path: str) -> None:
        self.integrator.gain = np.asarray(self.params.gain, dtype=float)
        self.integrator.leak = np.asarray(self.params.leak, dtype=float)
        self.integrator._keep = 1.0 - self.integrator.leak

    def finish(self):
        return {"recon": {self.name: {**self.report, "calibration_iterations": int(self.C), "cache_key": self.key}}}

    # -- checkpoint and resume (aosim.Stage.state / restore) -----------------------------------
    def state(self) -> dict:
        """Return what a resumed run needs: commands, integrator, calibration, solver warm start.

        The calibration is restored, not measured again: a resume after it skips the SVD.

        Returns
        -------
        dict
            The commands (m), the integrator (commands, delay line, counters), the calibration as
            far as it went (interaction matrix D, the last push's slopes, the control matrix R once
            made, and what the summary reports of it) and a warm-started solver's last solution.
        """
        ig = self.integrator
        out = {
            "commands": self.commands,
            "report": dict(self.report),
            "integrator": {
                "c": ig._c,
                "fifo": ig._fifo,
                "head": int(ig._head),
                "n_saturated": int(ig.n_saturated),
                "frame": int(ig.frame),
            },
        }
        if self.params.method == "mvm":
            out["D"] = self.D
            if self.C:
                out["push"] = self.push
            if self.R is not None:
                out["R"] = self.R
        warm = self._solver_warm_state()
        if warm is not None:
            out["solver"] = warm
        return out

    def _solver_warm_state(self):
        """Return the array a warm-started solver carries from frame to frame, or None.

        SOR: its padded phase grid; sparse least squares: its last solution; None for FTR and MVM
        (nothing carried).
        """
        for attr in ("_P", "_x"):
            if self.solver is not None and isinstance(getattr(self.solver, attr, None), np.ndarray):
                return getattr(self.solver, attr)
        return None

    def restore(self, state: dict) -> None:
        ig = self.integrator
        self.commands[...] = state["commands"]
        self.report = dict(state["report"])
        saved = state["integrator"]
        ig._c[...] = saved["c"]  # in place: the integrator's read-only view stays valid
        ig._fifo[...] = saved["fifo"]
        ig._head, ig.n_saturated, ig.frame = int(saved["head"]), int(saved["n_saturated"]), int(saved["frame"])
        if self.params.method == "mvm":
            self.D = np.array(state["D"], dtype=np.float64)
            if "push" in state:
                self.push[...] = state["push"]
            if "R" in state:
                self.R = np.ascontiguousarray(state["R"], dtype=np.float32)
        warm = self._solver_warm_state()
        if warm is not None:
            warm[...] = state["solver"]
