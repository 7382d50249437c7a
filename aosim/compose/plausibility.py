"""Everything a run can be refused for is refused before it starts (issue #17 item 3).

Two passes, both raising :class:`ManifestError` (one line: file, key, what was expected; exit 2):

* :func:`check_sizes`, from ``validate_manifest`` before any stage computes its output shapes (which
  may allocate a pupil): every number is finite unless its default is not, the seed is usable, the
  iteration counts are bounded, and the memory estimate of every stage fits in the RAM available.
* :func:`check_run`, from ``aosim check`` and ``aosim up`` once the manifest is valid: derived
  quantities (phase pixel size, wind per step, sampling), physical plausibility (wavelengths outside
  0.1–30 µm, r0 outside 1 cm–1 m at 500 nm, telescope diameters outside 5 cm–100 m, and
  ``exposure_start >= iterations`` (no long exposure): refused unless ``--allow-implausible``) and, for
  ``aosim up``, free disk space for the outputs.

The rules read parameters by their names and units (``wavelength_m``, ``r0_m``, ``pupil_pixels``...),
not by stage class, so a new stage with the same parameter names is checked the same way. The memory
figures are estimates (bytes per pixel of each stage's largest arrays, measured on the shipped
stages: docs/elt.md), meant to refuse what cannot fit, not to predict the peak.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

from aosim.errors import ManifestError

SEED_MAX = 2**63 - 1
ITERATIONS_MAX = 10**9
WAVELENGTH_PLAUSIBLE_M = (0.1e-6, 30e-6)
WAVELENGTH_POSSIBLE_M = (1e-9, 1e-3)  # outside: refused even with --allow-implausible
R0_PLAUSIBLE_M = (0.01, 1.0)  # at 500 nm
DIAMETER_PLAUSIBLE_M = (0.05, 100.0)
PHASE_PIXEL_MIN_M = 1e-5  # a phase pixel below 10 µm is never a telescope
# bytes per pixel of a stage's largest square grid (screens, pupil fields, FFT buffers), from the
# peaks in docs/elt.md (1.1 GB for three 4096² screens, 1.76 GB for an 8192² PSF)
GRID_BYTES_PER_PIXEL = 32
MEMORY_HEADROOM = 0.9  # of MemAvailable


def _where(service: str, path: str) -> str:
    return f"services.{service}.params.{path}"


def _fields(obj, prefix: str = ""):
    """(dotted path, value, dataclass field) of every field of a Params tree (lists of dataclasses too)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            yield from _fields(value, path + ".")
        elif isinstance(value, list) and value and all(dataclasses.is_dataclass(v) for v in value):
            for i, v in enumerate(value):
                yield from _fields(v, f"{path}.{i}.")
        else:
            yield path, value, f


def _default_of(f):
    if f.default is not dataclasses.MISSING:
        return f.default
    return None


def _numbers(value):
    if isinstance(value, bool):
        return []
    if isinstance(value, (int, float)):
        return [value]
    if isinstance(value, (list, tuple)):
        return [v for v in value if isinstance(v, (int, float)) and not isinstance(v, bool)]
    return []


def check_sizes(manifest, file: str) -> None:
    """Refuse what would fail or allocate before anything runs (see the module docstring).

    Parameters
    ----------
    manifest : Manifest
        The manifest being validated (services' parameters built, no output specs yet).
    file : str
        Manifest file, for errors.

    Raises
    ------
    ManifestError
        If the seed, iteration counts or time step are out of range, a parameter is not finite (where
        its default is) or too large, or the stages' memory estimate exceeds 90 % of MemAvailable.
    """
    run = manifest.run
    if not (0 <= run.seed <= SEED_MAX):
        raise ManifestError(file, "run.seed", f"a seed from 0 to 2**63 - 1, got {run.seed}")
    if not (1 <= run.iterations <= ITERATIONS_MAX):
        raise ManifestError(
            file, "run.iterations", f"an iteration count from 1 to {ITERATIONS_MAX}, got {run.iterations}"
        )
    if not (0 < run.dt_s < math.inf):
        raise ManifestError(file, "run.dt_s", f"a finite time step > 0 s, got {run.dt_s}")
    if run.checkpoint_every > ITERATIONS_MAX:
        raise ManifestError(file, "run.checkpoint_every", f"an iteration count up to {ITERATIONS_MAX}")
    for s in manifest.services:
        for path, value, f in _fields(s.params):
            default = _default_of(f)
            infinite_ok = isinstance(default, float) and not math.isfinite(default)
            for v in _numbers(value):
                if isinstance(v, float) and not math.isfinite(v) and not infinite_ok:
                    raise ManifestError(file, _where(s.name, path), f"a finite number, got {v}")
                if isinstance(v, int) and abs(v) > 2**62:
                    raise ManifestError(file, _where(s.name, path), f"a number below 2**62, got {v}")
    need = memory_estimate(manifest)
    available = available_memory()
    if available is not None and need and sum(b for _, _, b in need) > MEMORY_HEADROOM * available:
        total = sum(b for _, _, b in need)
        service, key, _ = max(need, key=lambda t: t[2])
        parts = ", ".join(f"{n} {b / 2**30:.1f}" for n, _, b in sorted(need, key=lambda t: -t[2])[:3])
        raise ManifestError(
            file,
            key,
            f"sizes whose memory fits: the stages need ~{total / 2**30:.1f} GiB "
            f"(largest: {parts} GiB) and {available / 2**30:.1f} GiB is available",
        )


def available_memory() -> int | None:
    """Return MemAvailable of /proc/meminfo.

    Returns
    -------
    int or None
        Available memory in bytes; None where /proc/meminfo has none.
    """
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _get(params, name, default=None):
    return getattr(params, name, default)


def memory_estimate(manifest) -> list[tuple[str, str, float]]:
    """Estimate the memory of every stage with a pixel grid.

    Parameters
    ----------
    manifest : Manifest
        The manifest (services' parameters built).

    Returns
    -------
    list of tuple of (str, str, float)
        ``(service, the key that drives it, estimated bytes)``; a reconstructor with
        ``method = "mvm"`` adds its dense matrices.
    """
    out = []
    for s in manifest.services:
        p = s.params
        n = _get(p, "pupil_pixels")
        if not isinstance(n, int):
            continue
        key = _where(s.name, "pupil_pixels")
        grids = float(n) ** 2
        layers = _get(p, "layers")
        if isinstance(layers, list) and layers:
            grids *= len(layers)
        fft = _get(p, "fft_size") or 0
        samples = _get(p, "samples_per_lambda_over_d")
        if isinstance(samples, (int, float)) and math.isfinite(samples):
            side = fft if fft else samples * n
            targets = len(_get(p, "targets") or []) or 1
            grids = max(grids, float(side) ** 2 * (1 + targets / 4))
            if fft and float(fft) ** 2 > float(n) ** 2:
                key = _where(s.name, "fft_size")
        subaps, px = _get(p, "n_subaps"), _get(p, "pixels_per_subap")
        if isinstance(subaps, int) and isinstance(px, int):
            detector = float(subaps * px) ** 2 * 4  # padded sub-aperture fields
            if detector > grids:
                grids, key = detector, _where(s.name, "n_subaps")
        out.append((s.name, key, grids * GRID_BYTES_PER_PIXEL))
    # a dense interaction / control matrix: slopes × actuators
    slopes = max(
        (2 * _get(s.params, "n_subaps") ** 2 for s in manifest.services if isinstance(_get(s.params, "n_subaps"), int)),
        default=0,
    )
    for s in manifest.services:
        if _get(s.params, "method") == "mvm":
            acts = max(
                (
                    _get(d.params, "n_actuators") ** 2
                    for d in manifest.services
                    if isinstance(_get(d.params, "n_actuators"), int)
                ),
                default=0,
            )
            out.append((s.name, _where(s.name, "method"), float(slopes) * acts * 8 * 3))
    return out


# ---------------------------------------------------------------------------------- check_run
def _refuse(file, key, expected, implausible: bool, allow: bool) -> None:
    if implausible and allow:
        return
    raise ManifestError(file, key, expected + (" (or pass --allow-implausible)" if implausible else ""))


def check_run(manifest, allow_implausible: bool = False, out_dir: str | Path | None = None) -> None:
    """Check derived quantities and plausibility (module docstring), and the outputs' disk space.

    Parameters
    ----------
    manifest : Manifest
        The validated manifest.
    allow_implausible : bool, optional
        Accept physically implausible values (``--allow-implausible``); default False.
    out_dir : str or Path or None, optional
        The output folder whose free space is checked; None (default): not checked.

    Raises
    ------
    ManifestError
        On the first refused value: impossible always, implausible unless ``allow_implausible``.
    """
    file = str(manifest.path)
    run = manifest.run
    for s in manifest.services:
        p = s.params
        for path, value, f in _fields(p):
            name = path.rsplit(".", 1)[-1]
            if "wavelength_m" in name and name != "r0_wavelength_m":
                for v in _numbers(value):
                    _check_wavelength(file, _where(s.name, path), v, allow_implausible)
        _check_r0(file, s, allow_implausible)
        _check_geometry(file, s, run, allow_implausible)
        start = _get(p, "exposure_start")
        if isinstance(start, int) and start >= run.iterations:
            # a run with no long exposure is a mistake but for timing set-up (bench/elt_bench.py)
            _refuse(
                file,
                _where(s.name, "exposure_start"),
                f"an exposure start below run.iterations = {run.iterations} (got {start}: no frame would "
                f"reach the long exposure)",
                True,
                allow_implausible,
            )
    _check_isolation(file, manifest)
    _check_tls(file, manifest)
    if out_dir is not None:
        _check_disk(file, manifest, Path(out_dir))


def _check_tls(file, manifest) -> None:
    """With ``bus.tls``, the three PEM files of every host that runs services exist (docs/security.md)."""
    b = manifest.bus
    if not b.tls:
        return
    base = Path(manifest.path).resolve().parent
    hosts = sorted({s.host for s in manifest.services})
    for key in ("tls_ca", "tls_certificate", "tls_private_key"):
        value = getattr(b, key)
        if not value:
            raise ManifestError(
                file,
                f"bus.{key}",
                "a PEM file (bus.tls = true needs tls_ca, tls_certificate and "
                'tls_private_key; "{host}" is replaced by the host name)',
            )
        for host in hosts:
            p = Path(value.replace("{host}", host))
            p = p if p.is_absolute() else base / p
            if not p.is_file():
                raise ManifestError(file, f"bus.{key}", f"an existing PEM file for host {host!r}, got {str(p)!r}")


def _check_isolation(file, manifest) -> None:
    """``bus.isolate_participants`` builds on the credential and brings its own certificates (not bus.tls's).

    Across hosts the certificates come from ``aosim credential FILE --isolation``: the launcher checks them.
    """
    b = manifest.bus
    if not b.isolate_participants:
        return
    if not b.auth:
        raise ManifestError(file, "bus.isolate_participants", "bus.auth = true (isolation builds on the credential)")
    if b.tls:
        raise ManifestError(
            file,
            "bus.isolate_participants",
            "bus.tls = false: isolation makes the run's own certificates, one per participant",
        )


def _check_wavelength(file, key, v, allow):
    hint = " (µm given as metres?)" if 0.1 <= v <= 30 else ""
    lo, hi = WAVELENGTH_POSSIBLE_M
    if not (lo <= v <= hi):
        raise ManifestError(file, key, f"a wavelength in metres from {lo:g} to {hi:g} m, got {v:g}{hint}")
    lo, hi = WAVELENGTH_PLAUSIBLE_M
    if not (lo <= v <= hi):
        _refuse(
            file, key, f"a wavelength in metres from 0.1 to 30 µm ({lo:g}-{hi:g} m), got {v:g} m{hint}", True, allow
        )


def _check_r0(file, s, allow):
    r0, lam = _get(s.params, "r0_m"), _get(s.params, "r0_wavelength_m", 500e-9)
    if not isinstance(r0, (int, float)) or not isinstance(lam, (int, float)) or lam <= 0:
        return
    _check_wavelength(file, _where(s.name, "r0_wavelength_m"), lam, allow)
    r0_500 = r0 * (500e-9 / lam) ** 1.2
    lo, hi = R0_PLAUSIBLE_M
    if not (lo <= r0_500 <= hi):
        _refuse(
            file, _where(s.name, "r0_m"), f"a Fried parameter from 1 cm to 1 m at 500 nm, got {r0_500:g} m", True, allow
        )


def _check_geometry(file, s, run, allow):
    p = s.params
    d, n = _get(p, "telescope_diameter_m"), _get(p, "pupil_pixels")
    if not isinstance(d, (int, float)) or not isinstance(n, int) or n <= 0:
        return
    lo, hi = DIAMETER_PLAUSIBLE_M
    if not (lo <= d <= hi):
        _refuse(
            file,
            _where(s.name, "telescope_diameter_m"),
            f"a telescope diameter from {lo:g} to {hi:g} m, got {d:g} m",
            True,
            allow,
        )
    dx = d / n
    if dx < PHASE_PIXEL_MIN_M:
        raise ManifestError(
            file,
            _where(s.name, "telescope_diameter_m"),
            f"a phase pixel (telescope_diameter_m / pupil_pixels) of at least {PHASE_PIXEL_MIN_M:g} m, got {dx:g} m",
        )
    for i, layer in enumerate(_get(p, "layers") or []):
        v = _get(layer, "wind_speed_ms")
        if isinstance(v, (int, float)) and v * run.dt_s > d:
            raise ManifestError(
                file,
                _where(s.name, f"layers.{i}.wind_speed_ms"),
                f"wind that moves the screen less than the telescope diameter per step: "
                f"{v:g} m/s × run.dt_s {run.dt_s:g} s = {v * run.dt_s:g} m = {v * run.dt_s / dx:.3g} "
                f"phase pixels per step, across a {d:g} m pupil",
            )
    r0 = _get(p, "r0_m")
    if isinstance(r0, (int, float)) and r0 > 0 and dx > r0:
        _refuse(
            file,
            _where(s.name, "pupil_pixels"),
            f"phase pixels no larger than r0 = {r0:g} m (got {dx:g} m: the turbulence is not sampled)",
            True,
            allow,
        )
    subaps, px = _get(p, "n_subaps"), _get(p, "pixels_per_subap")
    lam, scale = _get(p, "wavelength_m"), _get(p, "pixel_scale_arcsec")
    if all(isinstance(x, (int, float)) for x in (subaps, px, lam, scale)) and subaps > 0:
        spot = lam / (d / subaps) / (math.pi / 180 / 3600)  # λ/d of a sub-aperture, arcsec
        if px * scale < spot:
            raise ManifestError(
                file,
                _where(s.name, "pixel_scale_arcsec"),
                f'a sub-aperture field (pixels_per_subap × pixel_scale_arcsec = {px * scale:g}") '
                f'at least the spot size λ/d = {spot:.3g}"',
            )


def _check_disk(file, manifest, out_dir: Path) -> None:
    need = 0.0
    for s in manifest.services:
        p = s.params
        targets = _get(p, "targets")
        n = _get(p, "pupil_pixels")
        samples = _get(p, "samples_per_lambda_over_d")
        if isinstance(targets, list) and isinstance(n, int) and isinstance(samples, (int, float)):
            side = _get(p, "fft_size") or samples * n
            need += len(targets) * float(side) ** 2 * 8 * 3  # long exposure, diffraction, last frame
    probe = out_dir
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return
    if need > free:
        raise ManifestError(
            file,
            "--out",
            f"an output folder with ~{need / 2**30:.2f} GiB free for the FITS "
            f"files; {probe} has {free / 2**30:.2f} GiB",
        )
