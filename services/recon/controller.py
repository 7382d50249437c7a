"""Leaky integrator with pure delay and saturation (pure numpy, no I/O).

Timing convention (frame k = the k-th call of :meth:`Integrator.step`):

* The WFS measures slopes s_k at frame k; the reconstructor gives the error Δ_k = R·s_k (command
  units, m of stroke; it is the *estimate of the residual* in command space, e.g. corner OPD).
* The controller holds a FIFO of ``delay_frames`` = D pending errors and computes

      c_k = (1 − leak) · c_{k−1} − gain · Δ_{k−D},        Δ_j = 0 for j < 0,  c_{−1} = 0,

  then clips c_k to ±stroke (if set). ``step`` returns c_k: a unit error at frame k first appears in
  the commands returned at frame k + D.
* The loop adds one more frame: the command c_k is applied to the DM after frame k and is seen by the
  WFS at frame k + 1 (s_{k+1} measures φ_{k+1} + DM(c_k)). The total loop latency is therefore
  1 + D frames. With the plant s_{k+1} ∝ φ + c_k (DM OPD *adds* to the wavefront, D = G the identity
  in command space) the loop error obeys e_{k+1} = (1 − leak)e_k − gain·e_{k−D} + leak·φ, i.e. for
  D = 0 e_k = (1 − g)^k e_0 (stable for 0 < g < 2), for D = 1 stable for 0 < g < 1, and the
  steady-state error of a leaky loop on a constant φ is leak·φ / (leak + gain).
  If the DM's OPD subtracts from the wavefront, use a measured interaction matrix (whose inverse
  carries the sign) or negate the error. In aosim the WFS *sums* the DM surface layers with the
  atmosphere along the line of sight (services/wfs/stage.py), so residual = φ + surface(c): this
  convention, and a Fried reconstructor's output φ̂ (SOR, sparse-LS, pinv(G)) is Δ directly. (Only
  the ``fit`` helpers of services.dm.mirrors use "corrected = φ − surface(fit(φ))".)

Saturation: after each update the *state* is clipped to ±stroke (so the integrator cannot wind up
beyond the stroke), or a custom ``saturate(c) -> None`` hook modifies c in place.
``gain`` may be a scalar or a per-command vector (n_commands,) (modal gains after a modal
projection, or zero for commands you want frozen); ``leak`` likewise.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["Integrator"]


class Integrator:
    """Leaky integrator c_k = (1 − leak)·c_{k−1} − gain·Δ_{k−delay_frames}, clipped to ±stroke.

    All buffers are allocated once. ``step`` returns a read-only view of the internal command vector
    (it changes at the next step; copy it to keep it).

    Parameters
    ----------
    n_commands : int
        Length of the command vector (all DMs concatenated).
    gain : float or array_like of float, shape (n_commands,)
        Loop gain, dimensionless (0 < gain < 2 for delay_frames = 0).
    leak : float or array_like of float, shape (n_commands,), default 0.0
        Leak per frame, in [0, 1).
    delay_frames : int, default 0
        Extra pure delay D ≥ 0 in frames inside the controller (FIFO), on top of the loop's own one
        frame (see module docstring).
    stroke : float or array_like of float, shape (n_commands,), optional
        Half-range in metres: commands are clipped to ±stroke (None: no clip).
    saturate : callable, optional
        Hook ``f(c)`` that modifies c (n_commands,) in place after the clip.
    reconstructor : ndarray, sparse matrix or callable, optional
        R for :meth:`step_slopes`: an ndarray / sparse matrix (n_commands, n_slopes) applied as
        R @ s, or a callable s -> Δ (e.g. ``SORReconstructor.reconstruct``).

    Attributes
    ----------
    n_saturated : int
        Number of commands clipped at the last step.
    frame : int
        Number of steps since construction or the last :meth:`reset`.

    Raises
    ------
    ValueError
        If ``leak`` is outside [0, 1), ``delay_frames`` is not an integer ≥ 0, ``stroke`` < 0, or a
        vector parameter does not have shape (n_commands,).
    """

    def __init__(
        self,
        n_commands: int,
        gain,
        leak=0.0,
        delay_frames: int = 0,
        stroke=None,
        saturate: Callable[[np.ndarray], None] | None = None,
        reconstructor=None,
    ):
        self.n_commands = int(n_commands)
        self.gain = self._param(gain, "gain")
        self.leak = self._param(leak, "leak")
        if np.any(self.leak < 0) or np.any(self.leak >= 1):
            raise ValueError("leak must be in [0, 1)")
        if int(delay_frames) != delay_frames or delay_frames < 0:
            raise ValueError("delay_frames must be an integer ≥ 0")
        self.delay_frames = int(delay_frames)
        self.stroke = None if stroke is None else self._param(stroke, "stroke")
        if self.stroke is not None and np.any(self.stroke < 0):
            raise ValueError("stroke must be ≥ 0")
        self.saturate = saturate
        self.reconstructor = reconstructor
        self._c = np.zeros(self.n_commands)
        self._view = self._c.view()
        self._view.flags.writeable = False
        self._fifo = np.zeros((max(self.delay_frames, 1), self.n_commands))
        self._head = 0
        self._tmp = np.zeros(self.n_commands)
        self._keep = 1.0 - self.leak
        self.n_saturated = 0
        self.frame = 0

    def _param(self, x, name):
        a = np.asarray(x, dtype=float)
        if a.ndim == 0:
            return a.copy()
        if a.shape != (self.n_commands,):
            raise ValueError(f"{name} must be a scalar or shape ({self.n_commands},)")
        return a.copy()

    @property
    def commands(self) -> np.ndarray:
        """Current commands c_k, (n_commands,) m (read-only view)."""
        return self._view

    def reset(self) -> None:
        """Zero the commands and the delay line; frame counter back to 0."""
        self._c.fill(0.0)
        self._fifo.fill(0.0)
        self._head = 0
        self.n_saturated = 0
        self.frame = 0

    def step(self, error) -> np.ndarray:
        """Advance one frame: push Δ_k, update and return c_k.

        Parameters
        ----------
        error : array_like of float, shape (n_commands,)
            The error Δ_k in command units (metres of stroke).

        Returns
        -------
        ndarray of float, shape (n_commands,)
            The commands c_k in metres (a read-only view that the next step changes).

        Raises
        ------
        ValueError
            If ``error`` has the wrong shape.
        """
        e = np.asarray(error, dtype=float)
        if e.shape != (self.n_commands,):
            raise ValueError(f"error must have shape ({self.n_commands},), got {e.shape}")
        if self.delay_frames:
            slot = self._fifo[self._head]
            self._tmp[:] = slot  # Δ_{k−D}
            slot[:] = e  # Δ_k waits D frames
            self._head = (self._head + 1) % self.delay_frames
            use = self._tmp
        else:
            use = e
        c = self._c
        c *= self._keep
        np.multiply(self.gain, use, out=self._tmp)
        c -= self._tmp
        if self.stroke is not None:
            self.n_saturated = int(np.count_nonzero(np.abs(c) > self.stroke))
            np.clip(c, -self.stroke, self.stroke, out=c)
        if self.saturate is not None:
            self.saturate(c)
        self.frame += 1
        return self._view

    def step_slopes(self, slopes) -> np.ndarray:
        """Reconstruct Δ_k = R·s_k with the configured ``reconstructor``, then :meth:`step`.

        Parameters
        ----------
        slopes : array_like of float, shape (n_slopes,)
            The slopes s_k in rad.

        Returns
        -------
        ndarray of float, shape (n_commands,)
            The commands c_k in metres (a read-only view that the next step changes).

        Raises
        ------
        RuntimeError
            If no reconstructor is configured.
        """
        R = self.reconstructor
        if R is None:
            raise RuntimeError("no reconstructor configured")
        delta = R(slopes) if callable(R) else R @ np.asarray(slopes, dtype=float)
        return self.step(delta)
