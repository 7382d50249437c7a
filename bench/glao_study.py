"""The paper's GLAO trends from a sweep of compose/glao-8m.toml over lgs.ring_radius_arcsec (issue #16).

Reads DIR/sweep.json (``aosim sweep compose/glao-8m.toml --over lgs.ring_radius_arcsec=250,450,550,700
--seeds N ...``) and prints, per ring radius, Strehl and FWHM (mean ± s.e.m. over seeds) at each field
angle, then the paper's three trends as paired statistics over seeds (the seeds are the same turbulence
for every radius, so differences between radii are taken seed by seed):

1. correction inside the ring: on-axis Strehl against the uncorrected long-exposure theory (0.712 %);
2. a smaller ring corrects better near the axis: Strehl(0″, smallest R) − Strehl(0″, largest R);
3. and falls off faster: [S(0″) − S(edge)] of the smallest R minus that of the largest R, the edge
   being the last field point;
4. correction falling beyond the ring, per radius: the mean Strehl of the three innermost targets minus
   that of the three outermost.

Only seeds that every radius completed enter the paired statistics (a sweep cut short runs seeds
slowest, so it leaves whole seeds).

Each as mean ± s.e.m. (paired differences over seeds, ddof = 1) and z = mean / s.e.m.

Run: .venv/bin/python bench/glao_study.py DIR
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

UNCORRECTED_STREHL = 0.0071171  # aosim.optics.long_exposure.long_exposure_strehl(8, 0, 1.25e-6, 0.17, 25)


def per_seed(doc: dict) -> dict[float, dict[int, dict[str, dict]]]:
    """radius -> seed -> target -> science summary."""
    out: dict = {}
    for r in doc["runs"]:
        if r["status"] == "completed":
            out.setdefault(r["values"]["lgs.ring_radius_arcsec"], {})[r["seed"]] = r["summary"]["science"]
    return out


def stats(values) -> tuple[float, float]:
    n = len(values)
    m = sum(values) / n
    sem = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1) / n) if n > 1 else float("nan")
    return m, sem


def trends(doc: dict) -> dict:
    runs = per_seed(doc)
    radii = sorted(runs)
    seeds = sorted(set.intersection(*(set(runs[R]) for R in radii)))
    names = sorted(runs[radii[0]][seeds[0]], key=lambda n: math.hypot(*runs[radii[0]][seeds[0]][n]["position_arcsec"]))
    on, edge = names[0], names[-1]
    lo, hi = radii[0], radii[-1]
    s = {R: {k: [runs[R][k2][n]["strehl"] for k2 in seeds] for n in names for k in [n]} for R in radii}
    inside = stats([v - UNCORRECTED_STREHL for v in s[lo][on]])
    near = stats([a - b for a, b in zip(s[lo][on], s[hi][on])])
    fall = stats([(a0 - a1) - (b0 - b1) for a0, a1, b0, b1 in zip(s[lo][on], s[lo][edge], s[hi][on], s[hi][edge])])
    inner, outer = names[:3], names[-3:]
    falling = {
        R: stats([sum(s[R][n][i] for n in inner) / 3 - sum(s[R][n][i] for n in outer) / 3 for i in range(len(seeds))])
        for R in radii
    }
    return {
        "inner_minus_outer": falling,
        "radii": radii,
        "seeds": seeds,
        "targets": names,
        "inside_ring": inside,
        "smaller_ring_on_axis": near,
        "smaller_ring_falls_faster": fall,
    }


def main():
    d = Path(sys.argv[1])
    doc = json.loads((d / "sweep.json").read_text())
    print(
        f"{doc['manifest']}: {doc['n_completed']}/{doc['n_runs']} runs, {doc['iterations']} iterations, "
        f"seeds {doc['seeds']}, --set {doc['set']}"
    )
    for p in doc["points"]:
        ts = sorted(p["science"].values(), key=lambda t: t["field_angle_arcsec"])
        print(f"\nR = {p['values']['lgs.ring_radius_arcsec']}″ ({p['n_seeds']} seeds)")
        print("  angle″   Strehl %          FWHM ″")
        for t in ts:
            print(
                f"  {t['field_angle_arcsec']:6.0f}   {t['strehl']['mean'] * 100:6.3f} ± {t['strehl']['sem'] * 100:5.3f}   "
                f"{t['fwhm_arcsec']['mean']:6.4f} ± {t['fwhm_arcsec']['sem']:6.4f}"
            )
    t = trends(doc)
    print(f"\npaired over seeds {t['seeds']}, smallest R {t['radii'][0]}″ vs largest {t['radii'][-1]}″:")
    for key, label in (
        ("inside_ring", "S(0″, smallest R) − uncorrected theory"),
        ("smaller_ring_on_axis", "S(0″) smallest R − largest R"),
        ("smaller_ring_falls_faster", "[S(0″) − S(edge)] smallest R − largest R"),
    ):
        m, sem = t[key]
        print(f"  {label:<45} {m * 100:+7.3f} ± {sem * 100:5.3f} %   z = {m / sem:+5.1f}")
    for R, (m, sem) in t["inner_minus_outer"].items():
        label = f"R = {R}″: inner three − outer three targets"
        print(f"  {label:<45} {m * 100:+7.3f} ± {sem * 100:5.3f} %   z = {m / sem:+5.1f}")


if __name__ == "__main__":
    main()
