"""``aosim plot DIR``: figures of a run (``summary.json`` + FITS) or of a sweep (``sweep.json``), as PNG.

A run directory gives
- ``psf.png``: log10 of each target's long-exposure PSF (sum 1), axes in arcsec;
- ``strehl_vs_iteration.png``: each target's instantaneous Strehl (FITS extension STREHLTS) against the
  loop iteration;
- ``field.png``: long-exposure Strehl, FWHM and EE50/EE80 radii (arcsec) against field angle (arcsec).

A sweep directory gives the paper's two GLAO figures, ``sweep_strehl.png`` and ``sweep_fwhm.png``:
Strehl and FWHM against field angle, one curve per swept value (per combination, with several swept
keys), error bars the standard error of the mean over the seeds.

Every curve figure also writes ``NAME.json`` beside its PNG: the axis labels and, per curve, its label,
colour (RGB 0-1), data (x, y, yerr) and where each point's marker centre lies in the PNG (pixels from
the top-left), so a test or a script can check what the picture shows against the numbers.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

DPI = 100
SIZE_IN = (8.0, 5.0)  # curve figures: 800 × 500 px


def plot(directory, out=None) -> list[Path]:
    """Plot a run or a sweep directory.

    Parameters
    ----------
    directory : str or Path
        Path holding ``sweep.json`` (a sweep) or ``summary.json`` (a run).
    out : str or Path, optional
        Where the PNGs go (default: ``directory``).

    Returns
    -------
    list of Path
        The PNG paths written (each curve figure with its ``NAME.json`` beside it).

    Raises
    ------
    AosimError
        When ``directory`` holds neither file.
    """
    from aosim.errors import AosimError

    d = Path(directory)
    out = Path(out) if out else d
    out.mkdir(parents=True, exist_ok=True)
    if (d / "sweep.json").exists():
        return plot_sweep(json.loads((d / "sweep.json").read_text()), out)
    if (d / "summary.json").exists():
        return plot_run(d, out)
    raise AosimError(f"{d}: neither sweep.json (a sweep) nor summary.json (a run) is there")


def _figure(figsize=SIZE_IN):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.figure(figsize=figsize, dpi=DPI)


def _save(fig, path: Path, axes_curves: list[tuple]) -> Path:
    """Save at DPI (no tight bbox, so data → pixel transforms hold) with the JSON of every curve."""
    import matplotlib.pyplot as plt

    fig.canvas.draw()
    width, height = fig.canvas.get_width_height()
    doc = {"png": path.name, "width": width, "height": height, "axes": []}
    for ax, curves in axes_curves:
        entry = {"xlabel": ax.get_xlabel(), "ylabel": ax.get_ylabel(), "title": ax.get_title(), "curves": []}
        for c in curves:
            xy = np.column_stack([c["x"], c["y"]]).astype(float)
            ok = np.all(np.isfinite(xy), axis=1)
            px = ax.transData.transform(xy[ok]) if ok.any() else np.zeros((0, 2))
            entry["curves"].append(
                {
                    **{k: v for k, v in c.items() if k != "line"},
                    "pixels": [[float(a), float(height - b)] for a, b in px],
                }
            )
        doc["axes"].append(entry)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    path.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    return path


def _curve(ax, x, y, yerr=None, label="", marker="o"):
    x = [float("nan") if v is None else float(v) for v in x]
    y = [float("nan") if v is None else float(v) for v in y]
    err = None if yerr is None else [0.0 if v is None else float(v) for v in yerr]
    if err is not None and any(e > 0 for e in err):
        line = ax.errorbar(x, y, yerr=err, marker=marker, markersize=6, capsize=3, label=label)[0]
    else:
        line = ax.plot(x, y, marker=marker, markersize=6, label=label)[0]
    import matplotlib.colors as mc

    return {"label": label, "color": list(mc.to_rgb(line.get_color())), "x": x, "y": y, "yerr": err, "line": line}


# ----------------------------------------------------------------------------- sweeps
def _point_label(values: dict) -> str:
    return ", ".join(f"{k.split('.')[-1]} = {v}" for k, v in values.items())


def plot_sweep(doc: dict, out: Path) -> list[Path]:
    """Plot ``sweep_strehl.png`` and ``sweep_fwhm.png`` from a sweep.json document.

    Parameters
    ----------
    doc : dict
        The ``sweep.json`` document (:func:`aosim.study.sweep.collect`).
    out : Path
        Where the PNGs go.

    Returns
    -------
    list of Path
        The two PNG paths.
    """
    written = []
    # seeds per point as run (a sweep cut short has fewer than it asked for, not the same at every point)
    counts = sorted({p.get("n_seeds", 0) for p in doc["points"] if p.get("n_seeds")}) or [0]
    n = str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
    for fig_name, key, ylabel, scale in (
        ("sweep_strehl", "strehl", "long-exposure Strehl ratio (%)", 100.0),
        ("sweep_fwhm", "fwhm_arcsec", "FWHM (arcsec)", 1.0),
    ):
        fig = _figure()
        ax = fig.add_subplot(1, 1, 1)
        curves = []
        for p in doc["points"]:
            targets = sorted(p["science"].values(), key=lambda t: t["field_angle_arcsec"])
            if not targets:
                continue
            x = [t["field_angle_arcsec"] for t in targets]
            y = [None if t[key]["mean"] is None else t[key]["mean"] * scale for t in targets]
            e = [None if t[key]["sem"] is None else t[key]["sem"] * scale for t in targets]
            label = _point_label(p["values"]) + (f" (n = {p.get('n_seeds')})" if len(counts) > 1 else "")
            c = _curve(ax, x, y, e, label)
            c["point"] = p["point"]
            curves.append(c)
        lam = {t["wavelength_m"] for p in doc["points"] for t in p["science"].values()}
        ax.set_xlabel("field angle from the axis (arcsec)")
        ax.set_ylabel(ylabel)
        ax.set_title(
            f"{Path(doc['manifest']).stem}: {ylabel.split(' (')[0]} at "
            f"{', '.join(f'{v * 1e6:g} µm' for v in sorted(lam))}; mean ± s.e.m. of {n} seed(s)"
        )
        ax.grid(True, alpha=0.3)
        if curves:  # in the sweep's order (matplotlib would list plain lines before error-bar ones)
            ax.legend([c["line"] for c in curves], [c["label"] for c in curves], fontsize=8)
        written.append(_save(fig, out / f"{fig_name}.png", [(ax, curves)]))
    return written


# ----------------------------------------------------------------------------- runs
def _targets(summary: dict) -> list[tuple[str, dict]]:
    sci = summary.get("science") or {}
    return sorted(sci.items(), key=lambda kv: math.hypot(*kv[1]["position_arcsec"]))


def plot_run(d: Path, out: Path) -> list[Path]:
    """Plot ``psf.png``, ``strehl_vs_iteration.png`` and ``field.png`` of a run directory.

    Parameters
    ----------
    d : Path
        The run directory (``summary.json`` and FITS).
    out : Path
        Where the PNGs go.

    Returns
    -------
    list of Path
        The three PNG paths.

    Raises
    ------
    AosimError
        When the summary has no science targets.
    """
    summary = json.loads((d / "summary.json").read_text())
    targets = _targets(summary)
    if not targets:
        from aosim.errors import AosimError

        raise AosimError(f"{d}/summary.json: no science targets to plot")
    return [
        _plot_psfs(d, out, summary, targets),
        _plot_series(d, out, summary, targets),
        _plot_field(out, summary, targets),
    ]


def _plot_psfs(d, out, summary, targets) -> Path:
    from astropy.io import fits

    n = len(targets)
    cols = min(n, 5)
    rows = math.ceil(n / cols)
    fig = _figure((3.0 * cols + 1.0, 3.0 * rows + 0.6))
    axes: list[tuple] = []  # (matplotlib Axes, curves), as _save takes them
    for i, (name, t) in enumerate(targets):
        data = fits.getdata(d / t.get("fits", f"science_{name}.fits")).astype(float)
        scale = t["pixel_scale_arcsec"]
        half = data.shape[0] / 2 * scale
        ax = fig.add_subplot(rows, cols, i + 1)
        im = ax.imshow(
            np.log10(np.maximum(data, 1e-12)),
            origin="lower",
            cmap="inferno",
            extent=(-half, half, -half, half),
            vmin=np.log10(max(data.max(), 1e-12)) - 5,
        )
        ax.set_title(f"{name} at {t['position_arcsec']}″", fontsize=9)
        ax.set_xlabel("x (arcsec)", fontsize=8)
        ax.set_ylabel("y (arcsec)", fontsize=8)
        ax.tick_params(labelsize=7)
        axes.append((ax, []))
    fig.colorbar(im, ax=[a for a, _ in axes], label="log10 PSF (sum 1)", shrink=0.8)
    fig.suptitle(f"{summary['run']['name']}: long-exposure PSFs ({targets[0][1]['exposure_frames']} frames)")
    return _save(fig, out / "psf.png", axes)


def _plot_series(d, out, summary, targets) -> Path:
    from astropy.io import fits

    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    curves = []
    for name, t in targets:
        with fits.open(d / t.get("fits", f"science_{name}.fits")) as hdus:
            if "STREHLTS" not in hdus:
                continue
            series = np.asarray(hdus["STREHLTS"].data, dtype=float)
            every = int(hdus[0].header.get("METEVERY", 1))
        x = np.arange(series.size) * every
        line = ax.plot(x, series, lw=0.8, label=name)[0]
        import matplotlib.colors as mc

        curves.append(
            {
                "label": name,
                "color": list(mc.to_rgb(line.get_color())),
                "x": [],
                "y": [],
                "yerr": None,
                "n": int(series.size),
                "mean": float(series.mean()) if series.size else None,
            }
        )
    ax.set_xlabel("loop iteration")
    ax.set_ylabel("instantaneous Strehl ratio")
    ax.set_title(f"{summary['run']['name']}: instantaneous Strehl (PSF peak)")
    ax.grid(True, alpha=0.3)
    if curves:
        ax.legend(fontsize=7, ncol=2)
    return _save(fig, out / "strehl_vs_iteration.png", [(ax, curves)])


def _plot_field(out, summary, targets) -> Path:
    fig = _figure((8.0, 9.0))
    x = [math.hypot(*t["position_arcsec"]) for _, t in targets]
    panels = []
    ax = fig.add_subplot(3, 1, 1)
    panels.append(
        (
            ax,
            [
                _curve(
                    ax, x, [t["strehl"] * 100 if t["strehl"] is not None else None for _, t in targets], label="Strehl"
                )
            ],
        )
    )
    ax.set_ylabel("long-exposure Strehl (%)")
    ax.set_title(f"{summary['run']['name']}: figures against field angle")
    ax = fig.add_subplot(3, 1, 2)
    panels.append((ax, [_curve(ax, x, [t["fwhm_arcsec"] for _, t in targets], label="FWHM")]))
    ax.set_ylabel("FWHM (arcsec)")
    ax = fig.add_subplot(3, 1, 3)
    panels.append(
        (
            ax,
            [
                _curve(ax, x, [t["ee50_arcsec"] for _, t in targets], label="EE50 radius"),
                _curve(ax, x, [t["ee80_arcsec"] for _, t in targets], label="EE80 radius", marker="s"),
            ],
        )
    )
    ax.set_ylabel("encircled-energy radius (arcsec)")
    ax.legend(fontsize=8)
    for a, _ in panels:
        a.set_xlabel("field angle from the axis (arcsec)")
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    return _save(fig, out / "field.png", panels)
