"""Run a manifest in this Python process and get its results as numpy arrays (``aosim.simulate``).

::

    import aosim
    m = aosim.load("scao-8m")
    result = aosim.simulate(m, iterations=200, set={"atmos.r0_m": 0.12}, seed=1)
    result.strehl["h"]               # long-exposure Strehl of target "h" (summary.json's figure)
    result.psf["h"]                  # (N, N) float32 long-exposure PSF, sum 1
    result.strehl_series["h"]        # (n,) float32 instantaneous Strehl of loop iterations 0, m, 2m, …

This is ``aosim up MANIFEST --single-process``: the same launcher (``launch(...,
single_process=True)``) runs the manifest as written to ``out_dir/manifest.toml``, so the PSFs, the
series and the summary's figures are bit-identical to that command's (tested). While it runs it is a
run like any other: ``aosim ps`` lists it and ``aosim ctl`` / ``aosim view`` attach to it.
"""

from __future__ import annotations

import dataclasses
import html
import shutil
import tempfile
from pathlib import Path

import numpy as np

from aosim.compose.document import ManifestDocument
from aosim.errors import ServiceFailed


@dataclasses.dataclass
class Result:
    """What a run produced, in memory.

    Parameters
    ----------
    summary : dict
        What ``summary.json`` holds (``run``, ``science`` by target, ``timing``, ``services``, ...).
    psf : dict of str to ndarray
        Long-exposure PSF of each science target, shape (N, N), float32, sum 1 (the FITS primary HDU).
    diffraction : dict of str to ndarray
        Diffraction-limited PSF at the same sampling, shape (N, N), float32 (FITS ``DIFFRACTION``).
    strehl_series : dict of str to ndarray
        Instantaneous Strehl (PSF peak) per metrics sample, shape (n,), float32 (FITS ``STREHLTS``).
    series_iterations : dict of str to ndarray
        Loop iteration of each sample of ``strehl_series``, shape (n,), int (0, m, 2m, … with
        m = ``science.metrics_every``).
    pixel_scale_arcsec : dict of str to float
        PSF pixel scale (arcsec per pixel) of each target.
    out_dir : Path or None
        Where the files are (``summary.json``, ``science_<target>.fits``, ``manifest.toml``); None
        when they went to a temporary folder, removed once read.
    """

    summary: dict
    psf: dict
    diffraction: dict
    strehl_series: dict
    series_iterations: dict
    pixel_scale_arcsec: dict
    out_dir: Path | None

    @property
    def status(self) -> str:
        """``completed`` or ``stopped`` (a failed run raises instead)."""
        return self.summary["run"]["status"]

    @property
    def targets(self) -> list[str]:
        """Names of the science targets whose PSF was read."""
        return list(self.psf)

    @property
    def strehl(self) -> dict:
        """Long-exposure Strehl of each target (``summary["science"][t]["strehl"]``)."""
        return {t: s.get("strehl") for t, s in (self.summary.get("science") or {}).items()}

    @classmethod
    def read(cls, out_dir, summary: dict | None = None) -> "Result":
        """Read the result of a finished run from its output folder (``aosim up --out DIR``).

        Parameters
        ----------
        out_dir : str or pathlib.Path
            The run's output folder (``summary.json``, ``science_<target>.fits``).
        summary : dict, optional
            The summary, if already read; default read from ``summary.json``.

        Returns
        -------
        Result
            The result; a target whose FITS file is not here (written on another host) has no PSF.
        """
        import json

        from astropy.io import fits

        out_dir = Path(out_dir)
        if summary is None:
            summary = json.loads((out_dir / "summary.json").read_text())
        psf, diffraction, series, iters, scale = {}, {}, {}, {}, {}
        for target in summary.get("science") or {}:
            path = out_dir / f"science_{target}.fits"
            if not path.exists():  # written where its science service ran (another host)
                continue
            with fits.open(path, memmap=False) as hdus:
                # native-endian float32 (FITS stores big-endian): the same values
                psf[target] = np.array(hdus[0].data, dtype=np.float32)
                diffraction[target] = np.array(hdus["DIFFRACTION"].data, dtype=np.float32)
                if "STREHLTS" in hdus:
                    series[target] = np.array(hdus["STREHLTS"].data, dtype=np.float32)
                    every = int(hdus[0].header.get("METEVERY", 1))
                    iters[target] = np.arange(series[target].size) * every
                scale[target] = float(hdus[0].header["PIXSCALE"])
        return cls(summary, psf, diffraction, series, iters, scale, out_dir)

    def _rows(self):
        for t, s in (self.summary.get("science") or {}).items():

            def fig(key, spec):
                return "—" if s.get(key) is None else format(s[key], spec)

            yield (
                t,
                f"{s.get('wavelength_m', float('nan')) * 1e6:.3f}",
                fig("strehl", ".4f"),
                fig("strehl_phase", ".4f"),
                fig("fwhm_arcsec", ".4f"),
                fig("residual_rms_nm", ".0f"),
            )

    def _head(self) -> str:
        run, t = self.summary["run"], self.summary.get("timing") or {}
        ms = t.get("iteration_ms_median")
        return (
            f"Result of {run['name']!r}: {run['status']} after {run['iterations_done']} iterations"
            + (f", {ms:.3f} ms/iteration median" if ms is not None else "")
            + f"; outputs {'in ' + str(self.out_dir) if self.out_dir else 'in memory'}"
        )

    def __repr__(self) -> str:
        lines = [self._head()]
        for t, lam, st, stp, fwhm, res in self._rows():
            lines.append(f'  {t:<10} λ={lam} µm  Strehl {st} (phase {stp})  FWHM {fwhm}"  residual {res} nm')
        return "\n".join(lines)

    def _repr_html_(self) -> str:
        e = html.escape
        head = "".join(
            f"<th>{h}</th>" for h in ("target", "λ (µm)", "Strehl", "Strehl (phase)", 'FWHM (")', "residual (nm)")
        )
        body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in self._rows())
        return f"<div>{e(self._head())}<table><tr>{head}</tr>{body}</table></div>"


def simulate(
    manifest,
    iterations: int | None = None,
    set: dict | None = None,
    seed: int | None = None,
    out_dir=None,
    progress: bool = False,
    run_id: str | None = None,
) -> Result:
    """Run a manifest in this process (all stages in one process, as ``aosim up --single-process``).

    Parameters
    ----------
    manifest : ManifestDocument, str or Path
        An editable manifest (``aosim.load``), a manifest file or a shipped manifest's name. Not
        changed: the edits below apply to a copy.
    iterations : int, optional
        Loop iterations (``run.iterations``); calibration iterations come on top.
    set : dict, optional
        ``{dotted path: value}``, the paths of ``--set`` (``"atmos.r0_m"``,
        ``"services.atmos.params.r0_m"``) and Python values.
    seed : int, optional
        ``run.seed``.
    out_dir : str or Path, optional
        Where to write ``manifest.toml`` (what ran), ``summary.json`` and the FITS files; by default
        a temporary folder, removed once the results are read into memory.
    progress : bool
        Show the progress line (on stderr).
    run_id : str, optional
        Bus name of the run (default ``run.name`` plus a random suffix).

    Returns
    -------
    Result
        Summary, PSFs and per-iteration series (numpy arrays).

    Raises
    ------
    ManifestError
        Before anything runs, naming the key and the expected value.
    ServiceFailed
        When a service fails during the run.
    """
    from aosim.runtime.launcher import launch

    doc = manifest.copy() if isinstance(manifest, ManifestDocument) else ManifestDocument.load(manifest)
    doc.update(set or {})
    if iterations is not None:
        doc.set("run.iterations", int(iterations))
    if seed is not None:
        doc.set("run.seed", int(seed))
    doc.check()  # every error before a folder or a process exists
    temporary = out_dir is None
    folder = Path(tempfile.mkdtemp(prefix=f"aosim-{doc.name or 'run'}-")) if temporary else Path(out_dir)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        path = doc.save(folder / "manifest.toml")
        # one BLAS thread, as `aosim up` has (cli.main): float32 results of some manifests (GLAO)
        # depend on it to the last bit, and this process may have loaded numpy with more
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            ran = launch(path, folder, single_process=True, progress=progress, run_id=run_id)
        if ran.status == "failed":
            raise ServiceFailed(ran.error or "run failed")
        result = Result.read(folder, ran.summary)
    finally:
        if temporary:
            shutil.rmtree(folder, ignore_errors=True)
    if temporary:
        result.out_dir = None
    return result
