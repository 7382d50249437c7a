"""GPU wavefront-sensing device (services.fpga_bridge.gpu_device) against the software WFS.

Every test runs against the device *process* twice: "array-cpu" (the GPU program with NumPy, on
every machine) and "gpu" (CuPy on a CUDA GPU), which is skipped, with the reason printed
(``pytest -rs``), where CuPy sees no GPU.

Tolerances
----------
* Noiseless centroids. Both sides compute in float32; they differ only in rounding (pocketFFT /
  cuFFT against FFTW, BLAS summation orders). Pixel values carry a relative error of order
  log2(N)·2⁻²⁴ (FFT) + √N·2⁻²⁴ (the length-N pixel-integration sums) ≈ 1e-6 of the peak; a
  centroid Σx·I/ΣI, with |x| ≤ P/2, then moves by at most ≈ (P/2)·2·1e-6 ≈ 1e-5 px for P = 8.
  The test allows 2e-5 px (observed on the CPU path: 7e-8 px) and 1e-5 of the peak per pixel.
* Noise. The device draws from its own generator (a GPU one, on a GPU), so noisy frames are
  compared in distribution: the centroid noise variance pooled over M frames × B spots × 2 axes
  has a relative standard error √(2/ν) with ν ≈ 2·B·(M − 1) degrees of freedom on each side; the
  two variances must agree within 4 standard errors of their ratio, √(2/ν_a + 2/ν_b). Mean frames
  are compared pixel by pixel with z = Δ/√(var_a/M + var_b/M); the largest |z| over B·P² pixels
  of independent normals exceeds 5.5 with probability ≈ 2e-4 at these sizes.
"""

from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from aosim.optics.pupil import make_pupil
from aosim.optics.units import ARCSEC
from tests.helpers import HANG_GUARD_S, REPLY_GUARD_S
from aosim.services.fpga_bridge.client import DeviceClient, DeviceError
from aosim.services.fpga_bridge.phase_pipeline import PhasePipeline, gpu_available, tables_from_sensor
from aosim.optics.detector import Detector
from aosim.optics.shack_hartmann import ShackHartmann

ROOT = Path(__file__).resolve().parents[2]
GPU_OK, GPU_WHY = gpu_available()
KINDS = ["array-cpu", pytest.param("gpu", marks=pytest.mark.skipif(not GPU_OK, reason=f"no GPU device: {GPU_WHY}"))]
FLUX = 2000.0


def make_sensor(centroider="cog", u=1, n=96, n_subaps=12):
    pupil = make_pupil(n, 8.0, 0.14)
    return ShackHartmann(
        pupil,
        8.0 / n,
        n_subaps,
        650e-9,
        0.3 * ARCSEC,
        8,
        centroider=centroider,
        threshold=0.1,
        weights_fwhm_px=3.0,
        phase_oversampling=u,
        flux=FLUX,
    )


def turbulent_opd(n, seed=3, rms_m=3e-7):
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(n)
    k = np.hypot(*np.meshgrid(f, f))
    k[0, 0] = 1.0
    spec = (rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))) * k ** (-11 / 6)
    spec[0, 0] = 0
    opd = np.fft.ifft2(spec).real
    return (opd / opd.std() * rms_m).astype(np.float32)


def device(kind, sensor, detector=None, seed=1, **kw):
    # each reply may take as long as a loaded machine needs (the client's own default is 5 s)
    dev = DeviceClient(kind, **{"timeout_s": REPLY_GUARD_S, **kw})
    dev.hello()
    dev.configure_phase(tables_from_sensor(sensor, detector), seed)
    return dev


@pytest.mark.parametrize("kind", KINDS)
def test_handshake_and_refusals(kind):
    sensor = make_sensor()
    with DeviceClient(kind, timeout_s=REPLY_GUARD_S) as dev:
        r = dev.hello()
        caps = r["capabilities"]
        assert r["version"] == 1 and caps["inputs"] == ["phase_f32"] and caps["arithmetic"] == "float32"
        assert set(caps["centroiders"]) == {"cog", "tcog", "wcog"}
        with pytest.raises(DeviceError, match="STATE.*FRAME before CONFIGURE"):
            dev.frame_phase(np.zeros((sensor.n, sensor.n), np.float32), FLUX, False)
        with pytest.raises(DeviceError, match="CONFIG.*phase_f32"):
            dev.request({"type": "CONFIGURE", "input": "images_f32"}, "STATUS")
        bad = tables_from_sensor(sensor)
        bad["pixel_matrix_t"] = bad["pixel_matrix_t"][:, :5]
        with pytest.raises(DeviceError, match="CONFIG.*do not match"):
            dev.configure_phase(bad, 1)
        bad = tables_from_sensor(sensor)
        bad["gather"] = bad["gather"] + sensor.n**2  # CuPy would wrap these silently
        with pytest.raises(DeviceError, match="CONFIG.*gather indices"):
            dev.configure_phase(bad, 1)
        dev.configure_phase(tables_from_sensor(sensor), 1)
        nan = np.zeros((sensor.n, sensor.n), np.float32)
        nan[3, 4] = np.nan
        with pytest.raises(DeviceError, match="FRAME.*non-finite"):
            dev.frame_phase(nan, FLUX, True)
        with pytest.raises(DeviceError, match="FRAME.*opd shape"):
            dev.frame_phase(np.zeros((8, 8), np.float32), FLUX, False)
        with pytest.raises(DeviceError, match="FRAME.*flux"):
            dev.frame_phase(np.zeros((sensor.n, sensor.n), np.float32), -1.0, False)
        cents, images = dev.frame_phase(np.zeros((sensor.n, sensor.n), np.float32), FLUX, False, want_images=True)
        assert cents.shape == (sensor.n_valid, 2) and images.shape == (sensor.n_valid, sensor.P, sensor.P)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("centroider,u", [("cog", 1), ("tcog", 1), ("wcog", 1), ("cog", 2)])
def test_noiseless_slopes_match_software_wfs(kind, centroider, u):
    sensor = make_sensor(centroider, u)
    with device(kind, sensor) as dev:
        for seed in (1, 2):
            opd = turbulent_opd(sensor.n, seed)
            slopes_cpu = sensor.measure(opd).copy()
            cents_cpu, spots_cpu = sensor.last_centroids_px.copy(), sensor.last_spots.copy()
            cents, images = dev.frame_phase(opd, FLUX, False, want_images=True)
            worst_px = float(np.abs(cents - cents_cpu).max())
            assert worst_px < 2e-5, f"{kind} {centroider} u={u}: centroids differ by {worst_px:.2e} px"
            assert np.abs(images - spots_cpu).max() < 1e-5 * spots_cpu.max()
            slopes = np.concatenate([cents[:, 0], cents[:, 1]]).astype(np.float32) * np.float32(sensor.pixel_scale_rad)
            slopes -= sensor.reference
            assert np.abs(slopes - slopes_cpu).max() < 2e-5 * sensor.pixel_scale_rad
            assert np.abs(slopes_cpu).max() > 0.1 * sensor.pixel_scale_rad  # a real test: the spots move


def test_pipeline_in_process_equals_the_device_process():
    """The array-cpu process is exactly this module's PhasePipeline with NumPy (no transport effect)."""
    sensor = make_sensor("tcog")
    opd = turbulent_opd(sensor.n)
    direct, _ = PhasePipeline(np, tables_from_sensor(sensor)).frame(opd, FLUX, False)
    with device("array-cpu", sensor) as dev:
        via, _ = dev.frame_phase(opd, FLUX, False)
    assert np.array_equal(direct, via)


@pytest.mark.parametrize("kind", KINDS)
def test_noise_statistics_match_software_detector(kind):
    sensor = make_sensor("cog")
    det = Detector(read_noise_e=3.0, background_e_per_px=5.0, gain_e_per_adu=2.0, bits=12, bias_adu=100.0)
    opd = turbulent_opd(sensor.n, 5)
    M, B = 150, sensor.n_valid
    rng = np.random.default_rng(11)
    cpu_c, cpu_f, dev_c, dev_f = [], [], [], []
    flux = 300.0  # faint: photon, read and background noise all matter
    with device(kind, sensor, det, seed=7) as dev:
        for _ in range(M):
            sensor.measure(opd, detector=det, rng=rng, flux=flux, noise=True)
            cpu_c.append(sensor.last_centroids_px.copy())
            cpu_f.append(sensor.last_frame.copy())
            c, f = dev.frame_phase(opd, flux, True, want_images=True)
            dev_c.append(c)
            dev_f.append(f)
    cpu_c, dev_c = np.array(cpu_c, np.float64), np.array(dev_c, np.float64)
    var_cpu, var_dev = cpu_c.var(axis=0, ddof=1).mean(), dev_c.var(axis=0, ddof=1).mean()
    nu = 2 * B * (M - 1)
    ratio = var_dev / var_cpu
    assert abs(ratio - 1) < 4 * math.sqrt(4 / nu), (var_cpu, var_dev)
    cpu_f, dev_f = np.array(cpu_f, np.float64), np.array(dev_f, np.float64)
    z = (dev_f.mean(0) - cpu_f.mean(0)) / np.sqrt((dev_f.var(0, ddof=1) + cpu_f.var(0, ddof=1)) / M + 1e-12)
    assert np.abs(z).max() < 5.5, float(np.abs(z).max())
    # quantisation really happened on the device: frames + background are whole multiples of the gain
    adu = (dev_f + 5.0 * sensor.illuminated_fraction[None, :, None, None]) / 2.0
    assert np.abs(adu - np.round(adu)).max() < 1e-3


@pytest.mark.parametrize("kind", KINDS)
def test_stopped_device_raises_within_timeout(kind):
    sensor = make_sensor()
    # a live device's replies are awaited as long as a loaded machine may need; the short timeout
    # under test applies from the moment the device is stopped
    dev = device(kind, sensor, timeout_s=REPLY_GUARD_S)
    opd = turbulent_opd(sensor.n)
    dev.frame_phase(opd, FLUX, False)
    proc = dev.proc
    dev.timeout_s = 1.0
    os.kill(proc.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=rf"{kind} device .*pid \d+.* did not answer FRAME .*timeout_s = 1.0"):
        dev.frame_phase(opd, FLUX, False)
    # it waited its timeout, not the set-up's patience (how much longer than 1 s is the machine's load)
    assert 1.0 <= time.monotonic() - t0 < REPLY_GUARD_S
    assert proc.wait(HANG_GUARD_S) is not None


@pytest.mark.skipif(GPU_OK, reason="a GPU is present: the no-GPU refusal cannot be provoked")
def test_gpu_device_without_gpu_says_why():
    with pytest.raises(DeviceError, match=r"(?s)gpu device .*exited with status 3.*no GPU"):
        DeviceClient("gpu", timeout_s=REPLY_GUARD_S)


def test_auto_picks_what_the_machine_has(tmp_path):
    from aosim.stage import RunInfo, StageContext
    from aosim.services.fpga_bridge import FPGABridgeWFS

    params = FPGABridgeWFS.Params(telescope_diameter_m=8.0, pupil_pixels=96, n_subaps=12)
    assert params.device == "auto"
    run = RunInfo(name="t", run_id="t", seed=1, dt_s=0.002, iterations=5)
    logs = []
    st = FPGABridgeWFS("wfs", params, run)
    st.setup(
        StageContext(
            name="wfs", run=run, rng=np.random.default_rng(0), input_specs={}, out_dir=tmp_path, log=logs.append
        )
    )
    try:
        assert st.kind == ("gpu" if GPU_OK else "emulated")
        assert any("device auto → " + st.kind in m for m in logs)
    finally:
        info = st.finish()
    assert info["wfs_device"]["wfs"]["kind"] == st.kind


@pytest.mark.parametrize("kind", KINDS)
def test_closed_loop_strehl_matches_software_wfs(kind, tmp_path):
    from aosim.runtime.launcher import launch

    def strehl(manifest, *sets, tag):
        res = launch(
            ROOT / "compose" / manifest,
            tmp_path / f"out-{tag}",
            iterations=300,
            single_process=True,
            progress=False,
            overrides=[f"recon.cache_dir={tmp_path / 'cache'}", *sets],
            log=lambda m: None,
        )
        return res.summary

    sw = strehl("scao-8m.toml", tag="sw")["science"]["h"]["strehl"]
    summary = strehl("scao-8m-fpga.toml", f"wfs.device={kind!r}", tag=kind)
    dv = summary["science"]["h"]["strehl"]
    assert summary["wfs_device"]["wfs"]["kind"] == kind
    assert sw > 0.75
    # noiseless loop, float32 on both sides: the same loop up to rounding (0.01 is the bar)
    assert abs(dv - sw) < 0.01, (sw, dv)
