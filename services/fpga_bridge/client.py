"""Bridge side of the device protocol: spawn the device process, handshake, configure, frames.

Every reply is awaited at most ``timeout_s``; a device that stops answering, closes the
connection or answers ERROR raises :class:`DeviceError` (an AosimError naming the device).
"""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
import weakref
from pathlib import Path

import numpy as np

from aosim.errors import AosimError
from . import protocol as pr

REPO_ROOT = Path(__file__).resolve().parents[2]
READY_GUARD_S = 120.0  # the longest a starting device may take to say READY (s): a hang guard


class DeviceError(AosimError):
    """The FPGA device refused, failed or stopped answering; the message names the device."""


def _kill(proc: subprocess.Popen, sock: socket.socket | None, tmpdir: str | None) -> None:
    """Close the connection and end the device process (the finalizer: never leaves an orphan)."""
    try:
        if sock is not None:
            sock.close()
    except OSError:
        pass
    if proc.poll() is None:
        try:
            os.kill(proc.pid, signal.SIGCONT)  # a stopped process cannot act on SIGTERM
        except OSError:
            pass
        proc.terminate()
        try:
            proc.wait(2.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(2.0)
    for f in (proc.stdout, proc.stderr):
        try:
            if f:
                f.close()
        except OSError:
            pass
    if tmpdir:
        for p in Path(tmpdir).glob("*"):
            try:
                p.unlink()
            except OSError:
                pass
        try:
            os.rmdir(tmpdir)
        except OSError:
            pass


CONFIGURE_TIMEOUT_S = 120.0  # longest wait for a phase device's CONFIGURE (kernel compilation)

#: device kind -> (module run as the device process, its arguments)
DEVICE_PROGRAMS = {
    "emulated": ("aosim.services.fpga_bridge.device", ()),  # fixed-point FPGA model
    "gpu": ("aosim.services.fpga_bridge.gpu_device", ("--backend", "cupy")),  # float32 on a CUDA GPU
    "array-cpu": ("aosim.services.fpga_bridge.gpu_device", ("--backend", "numpy")),  # the GPU program on the CPU
}


class DeviceClient:
    """A connection to one device process that this client spawned.

    The constructor starts the device process, waits for its ``READY <address>`` line and connects;
    :meth:`hello` then negotiates the protocol version.

    Parameters
    ----------
    kind : str, default "emulated"
        "emulated" (services.fpga_bridge.device, spot images in, fixed-point slopes out), "gpu"
        (services.fpga_bridge.gpu_device with CuPy: OPD in, centroids out) or "array-cpu" (the
        same GPU program with NumPy).
    timeout_s : float, default 5.0
        Longest wait for any reply, in seconds (CONFIGURE of a phase device waits at least
        ``CONFIGURE_TIMEOUT_S``; start-up at least ``READY_GUARD_S``).
    transport : str, default "unix"
        "unix" (a Unix domain socket in a private temporary folder) or "tcp" (127.0.0.1, any port).
    device_args : tuple of str, default ()
        Extra command-line arguments for the device (tests).

    Raises
    ------
    DeviceError
        ``kind`` is unknown, or the device exits or does not become ready.
    """

    def __init__(
        self, kind: str = "emulated", timeout_s: float = 5.0, transport: str = "unix", device_args: tuple[str, ...] = ()
    ):
        if kind not in DEVICE_PROGRAMS:
            raise DeviceError(f"device {kind!r}: expected one of {', '.join(DEVICE_PROGRAMS)}")
        module, program_args = DEVICE_PROGRAMS[kind]
        self.kind, self.timeout_s = kind, float(timeout_s)
        self.seq = 0
        self.tmpdir = None
        if transport == "unix":
            self.tmpdir = tempfile.mkdtemp(prefix="aosim-fpga-")
            addr_args = ["--socket", os.path.join(self.tmpdir, "device.sock")]
        else:
            addr_args = ["--port", "0"]
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO_ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module, *addr_args, *program_args, *device_args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=str(REPO_ROOT),
            env=env,
        )
        self.sock = None
        self._finalizer = weakref.finalize(self, _kill, self.proc, None, self.tmpdir)
        self.name = f"{kind} device (pid {self.proc.pid})"
        addr = self._wait_ready()
        if transport == "unix":
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(self.timeout_s)
            s.connect(addr)
        else:
            host, port = addr.rsplit(":", 1)
            s = socket.create_connection((host, int(port)), timeout=self.timeout_s)
        s.settimeout(self.timeout_s)
        self.sock = s
        self._finalizer.detach()
        self._finalizer = weakref.finalize(self, _kill, self.proc, self.sock, self.tmpdir)
        self.address = addr
        self.info: dict = {}

    def _wait_ready(self) -> str:
        # a guard, not an expectation: the device says READY once its interpreter has started, which
        # on a loaded host takes what it takes; a device that exits first is reported at once below
        deadline = time.monotonic() + max(self.timeout_s, READY_GUARD_S)
        stdout, stderr = self.proc.stdout, self.proc.stderr
        assert stdout is not None and stderr is not None  # Popen(stdout=PIPE, stderr=PIPE) in __init__
        line = b""
        while time.monotonic() < deadline:
            r, _, _ = select.select([stdout], [], [], 0.1)
            if r:
                line += os.read(stdout.fileno(), 4096)
                if b"\n" in line:
                    text = line.split(b"\n", 1)[0].decode()
                    if text.startswith("READY "):
                        return text[6:].strip()
            if self.proc.poll() is not None:
                err = stderr.read().decode(errors="replace")[-2000:]
                self.close()
                raise DeviceError(f"{self.name} exited with status {self.proc.returncode} before it was ready:\n{err}")
        self.close()
        raise DeviceError(f"{self.name} did not become ready within {max(self.timeout_s, READY_GUARD_S)} s")

    # -- request / reply ----------------------------------------------------------------------
    def request(self, msg: dict, expect: str, timeout_s: float | None = None) -> dict:
        """Send ``msg`` and wait for the reply of type ``expect``.

        Parameters
        ----------
        msg : dict
            The message map without ``seq`` (the client numbers it).
        expect : str
            Message type of the expected reply, e.g. "STATUS", "SLOPES", "HELLO".
        timeout_s : float, optional
            Longest wait for the reply, in seconds; None: the client's ``timeout_s``.

        Returns
        -------
        dict
            The reply map (type ``expect``, the same ``seq``).

        Raises
        ------
        DeviceError
            On an ERROR reply, a timeout, a closed connection or a wrong reply (all but ERROR
            close the connection and end the device).
        """
        if self.sock is None:
            raise DeviceError(f"{self.name}: connection is closed")
        self.seq += 1
        msg = {**msg, "seq": self.seq}
        what = f"{msg['type']} seq {self.seq}"
        wait = self.timeout_s if timeout_s is None else float(timeout_s)
        try:
            self.sock.settimeout(wait)
            pr.send(self.sock, msg)
            reply = pr.recv(self.sock)
        except socket.timeout:
            self.close()
            raise DeviceError(
                f"{self.name} did not answer {what} within timeout_s = {wait} s "
                "(device hung or stopped); the loop is aborted"
            ) from None
        except (OSError, pr.ProtocolError) as e:
            rc = self.proc.poll()
            self.close()
            raise DeviceError(
                f"{self.name} failed during {what}: {e}"
                + (f" (device exited with status {rc})" if rc is not None else "")
            ) from None
        if reply.get("type") == "ERROR":
            raise DeviceError(f"{self.name} refused {what}: {reply.get('code')}: {reply.get('message')}")
        if reply.get("type") != expect or reply.get("seq") != self.seq:
            self.close()
            raise DeviceError(
                f"{self.name}: expected {expect} seq {self.seq}, got {reply.get('type')} seq {reply.get('seq')}"
            )
        return reply

    def hello(self, versions=pr.SUPPORTED_VERSIONS) -> dict:
        """Negotiate the protocol version (HELLO) and take the device's name and capabilities.

        Parameters
        ----------
        versions : sequence of int, default ``protocol.SUPPORTED_VERSIONS``
            Protocol versions offered.

        Returns
        -------
        dict
            The device's HELLO reply (``version``, ``device``, ``capabilities``, ``pid``); also kept
            in ``info``.

        Raises
        ------
        DeviceError
            The device refuses or chooses a version not offered.
        """
        r = self.request({"type": "HELLO", "versions": list(versions), "client": "aosim-fpga-bridge"}, "HELLO")
        if r.get("version") not in versions:
            raise DeviceError(f"{self.name} chose protocol version {r.get('version')}, not one of {list(versions)}")
        self.info = r
        self.name = f"{self.kind} device {r.get('device')!r} (pid {self.proc.pid})"
        return r

    def configure(self, **design) -> dict:
        """CONFIGURE the emulated fixed-point device (PROTOCOL.md §4).

        Parameters
        ----------
        **design
            The design fields, as :func:`services.fpga_bridge.fixedpoint.design_for_sensor` returns
            them; ``reference_q`` (int (2·n_valid,), Q(frac_bits) pixels, or None) is sent as an
            int64 array.

        Returns
        -------
        dict
            The STATUS reply (``state``, ``frames``, ``lsb_px``: the slope LSB in pixels).
        """
        msg = {"type": "CONFIGURE", **{k: v for k, v in design.items() if k != "reference_q"}}
        if design.get("reference_q") is not None:
            msg["reference_q"] = pr.pack_array(np.asarray(design["reference_q"]), "int64")
        return self.request(msg, "STATUS")

    def frame(self, images: np.ndarray) -> tuple[np.ndarray, float, int]:
        """Send spot images to the emulated device; return its fixed-point slopes.

        Parameters
        ----------
        images : ndarray of float32, shape (B, P, P)
            Detector frames of the B valid sub-apertures, photons (e⁻).

        Returns
        -------
        words : ndarray of int32, shape (2B,)
            Slope words [dx…, dy…] (centroid − reference), in units of ``lsb_px``.
        lsb_px : float
            Value of one slope word's LSB in pixels.
        flags : int
            Status flags of the frame (``fixedpoint.PIX_SAT`` …).
        """
        r = self.request({"type": "FRAME", "images": pr.pack_array(images, "float32")}, "SLOPES")
        return pr.unpack_array(r["slopes"], "int32"), float(r["lsb_px"]), int(r["flags"])

    def configure_phase(self, tables: dict, seed: int) -> dict:
        """CONFIGURE a phase-input device (PROTOCOL.md §6).

        Parameters
        ----------
        tables : dict
            The sensor tables from :func:`services.fpga_bridge.phase_pipeline.tables_from_sensor`
            (arrays sent as array maps in their own dtype, scalars as they are).
        seed : int
            Seed of the device's noise generator, 0 ≤ seed < 2**32.

        Returns
        -------
        dict
            The STATUS reply (``state``, ``frames``).
        """
        msg = {"type": "CONFIGURE", "input": "phase_f32", "seed": int(seed)}
        for k, v in tables.items():
            msg[k] = pr.pack_array(v, str(v.dtype)) if isinstance(v, np.ndarray) else v
        # the device compiles its kernels and plans the FFTs here: allow more than a frame's timeout
        return self.request(msg, "STATUS", timeout_s=max(self.timeout_s, CONFIGURE_TIMEOUT_S))

    def frame_phase(
        self, opd: np.ndarray, flux: float, noise: bool, want_images: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Send a pupil OPD to a phase-input device; return its centroids (and images).

        Parameters
        ----------
        opd : ndarray of float32, shape (n, n)
            Pupil optical path difference in metres.
        flux : float
            Photons per frame collected by a fully illuminated sub-aperture.
        noise : bool
            Apply the detector model (False: the noiseless spots).
        want_images : bool, default False
            Also return the spot images.

        Returns
        -------
        centroids : ndarray of float32, shape (B, 2)
            Raw centroids [cx, cy] in pixels from the detector centre (no reference subtracted).
        images : ndarray of float32, shape (B, P, P), or None
            The centroided frames (e⁻) if ``want_images``, else None.
        """
        r = self.request(
            {
                "type": "FRAME",
                "opd": pr.pack_array(opd, "float32"),
                "flux": float(flux),
                "noise": bool(noise),
                "want_images": bool(want_images),
            },
            "SLOPES",
        )
        images = pr.unpack_array(r["images"], "float32") if "images" in r else None
        return pr.unpack_array(r["centroids"], "float32"), images

    def close(self) -> None:
        """Say BYE if the device still answers (briefly), then end the process."""
        if self.sock is not None and self.proc.poll() is None:
            try:
                self.sock.settimeout(min(self.timeout_s, 0.5))
                self.seq += 1
                pr.send(self.sock, {"type": "BYE", "seq": self.seq})
                pr.recv(self.sock)
            except Exception:
                pass
        self._finalizer()
        self.sock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
