"""Sub-apertures per second: software WFS vs the emulated fixed-point device; the bridge's overhead.

Cases: the scao-8m sensor (16 × 16 sub-apertures, 8 × 8 pixels) and the paper's ELT sensor
(256 × 256 sub-apertures of 16 × 16 pixels, 8 phase pixels each: a 2048-px pupil, 42 m).
- software: ShackHartmann image creation + CoG in this process;
- device (in process): the fixed-point pipeline alone (services.fpga_bridge.fixedpoint), i.e. what the
  emulated device computes per frame;
- device (bridge): image creation here + FRAME/SLOPES round trip to the device process over its socket;
  bridge overhead = round trip − in-process pipeline (serialisation, socket copies, the other process).
- phase devices (OPD in, centroids out: the whole sensor on the device): "gpu" (CuPy, only where CuPy
  sees a GPU; otherwise the reason is printed) and "array-cpu" (the same program with NumPy). Timed as
  the FRAME round trip through the bridge and, for the GPU, the pipeline alone in this process
  (synchronised), so the round trip minus the pipeline is the bridge's overhead.

Run: .venv/bin/python bench/fpga_bench.py [--skip-elt] [--skip-array-cpu]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from aosim.optics.pupil import make_pupil
from aosim.optics.units import ARCSEC
from aosim.services.fpga_bridge import fixedpoint as fx
from aosim.services.fpga_bridge.client import DeviceClient
from aosim.services.fpga_bridge.phase_pipeline import PhasePipeline, gpu_available, tables_from_sensor
from aosim.optics.shack_hartmann import ShackHartmann


def timed(fn, repeat: int) -> float:
    fn()
    best = math.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def phase_device(kind, sensor, opd, flux, repeat):
    """(round trip s, pipeline-alone s or None) of one noiseless OPD frame on a phase device."""
    B = sensor.n_valid
    with DeviceClient(kind, timeout_s=300.0) as dev:
        dev.hello()
        dev.configure_phase(tables_from_sensor(sensor), seed=1)
        t_rt = timed(lambda: dev.frame_phase(opd, flux, False), repeat)
    t_alone = None
    if kind == "gpu":
        import cupy

        pipe = PhasePipeline(cupy, tables_from_sensor(sensor), seed=1)
        d_opd = cupy.asarray(opd)

        def run():
            pipe.frame(d_opd, flux, False)
            cupy.cuda.Device().synchronize()

        t_alone = timed(run, repeat)
    print(
        f"  {kind + ' device via the bridge':31s} {t_rt * 1e3:9.2f} ms   {B / t_rt:12.0f} sub-apertures/s "
        "(images + CoG)"
    )
    if t_alone is not None:
        print(
            f"  {kind + ' pipeline alone':31s} {t_alone * 1e3:9.2f} ms   {B / t_alone:12.0f} sub-apertures/s; "
            f"bridge overhead {(t_rt - t_alone) * 1e3:.2f} ms/frame"
        )
    return t_rt, t_alone


def case(label, n_px, diameter, n_sub, P, repeat, array_cpu=True):
    pupil = make_pupil(n_px, diameter, 0.0)
    sensor = ShackHartmann(pupil, diameter / n_px, n_sub, 600e-9, 0.25 * ARCSEC * 8 / P, P, 0.5)
    rng = np.random.default_rng(1)
    opd = (rng.standard_normal((n_px, n_px)) * 2e-8).astype(np.float32)
    flux = 1e4
    B = sensor.n_valid
    t_sw = timed(lambda: sensor.slopes_from_images(sensor.spots(opd, flux=flux)), repeat)
    t_img = timed(lambda: sensor.spots(opd, flux=flux), repeat)
    images = sensor.spots(opd, flux=flux).copy()
    d = fx.design_for_sensor(sensor, flux=flux)
    design = fx.Design(**{k: v for k, v in d.items() if k != "pixel_scale_rad"})
    t_fx = timed(lambda: fx.pipeline(images, design), repeat)
    with DeviceClient(timeout_s=120.0) as dev:
        dev.hello()
        dev.configure(**d)
        t_rt = timed(lambda: dev.frame(images), repeat)
    mb = images.nbytes / 2**20
    print(f"{label}: {B} valid sub-apertures, {P}x{P} px, frame {mb:.1f} MiB")
    print(f"  software WFS (images + CoG)     {t_sw * 1e3:9.2f} ms   {B / t_sw:12.0f} sub-apertures/s")
    print(f"  image creation alone            {t_img * 1e3:9.2f} ms")
    print(f"  emulated device, pipeline only  {t_fx * 1e3:9.2f} ms   {B / t_fx:12.0f} sub-apertures/s")
    print(f"  emulated device via the bridge  {t_rt * 1e3:9.2f} ms   {B / t_rt:12.0f} sub-apertures/s (centroiding)")
    print(
        f"  bridge overhead per frame       {(t_rt - t_fx) * 1e3:9.2f} ms   ({mb / max(t_rt - t_fx, 1e-9):.0f} MiB/s)"
    )
    ok, why = gpu_available()
    if ok:
        phase_device("gpu", sensor, opd, flux, repeat)
    else:
        print(f"  gpu device: not measured ({why})")
    if array_cpu:
        phase_device("array-cpu", sensor, opd, flux, repeat)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-elt", action="store_true")
    ap.add_argument("--skip-array-cpu", action="store_true", help="do not time the GPU program on the CPU")
    args = ap.parse_args()
    case("scao-8m sensor (16x16)", 128, 8.0, 16, 8, repeat=20, array_cpu=not args.skip_array_cpu)
    if not args.skip_elt:
        case("ELT sensor (256x256, 16x16 px)", 2048, 42.0, 256, 16, repeat=2, array_cpu=not args.skip_array_cpu)


if __name__ == "__main__":
    main()
