"""FPGA bridge: protocol v1 against the separate emulated-device process, fixed-point bound, loop."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from aosim.optics.pupil import make_pupil
from aosim.optics.units import ARCSEC
from aosim.services.fpga_bridge import fixedpoint as fx
from aosim.services.fpga_bridge.client import DeviceClient, DeviceError
from aosim.optics.detector import Detector
from aosim.optics.shack_hartmann import ShackHartmann
from tests.helpers import HANG_GUARD_S, REPLY_GUARD_S

ROOT = Path(__file__).resolve().parents[2]
FLUX = 1577.0  # photons per full sub-aperture of the scao-8m guide star (mag 8, 2 ms)


@pytest.fixture(scope="module")
def sensor():
    pupil = make_pupil(128, 8.0, 0.0)
    return ShackHartmann(pupil, 8.0 / 128, 16, 600e-9, 0.25 * ARCSEC, 8, 0.5)


def design_for(sensor, pixel_bits=16, frac_bits=10, acc_bits=48, out_bits=24, flux=FLUX):
    return fx.design_for_sensor(sensor, pixel_bits, frac_bits, acc_bits, out_bits, flux=flux)


def turbulent_opd(n=128, seed=1, rms_m=4e-7):
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(n)
    fx_, fy_ = np.meshgrid(f, f)
    k = np.hypot(fx_, fy_)
    k[0, 0] = 1.0
    spec = (rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))) * k ** (-11 / 6)
    spec[0, 0] = 0
    opd = np.fft.ifft2(spec).real
    return (opd / opd.std() * rms_m).astype(np.float32)


# -- protocol ---------------------------------------------------------------------------------
def test_handshake_configure_and_bad_config():
    with DeviceClient(timeout_s=REPLY_GUARD_S) as dev:
        assert dev.proc.pid != os.getpid() and dev.proc.poll() is None
        r = dev.hello()
        assert r["version"] == 1 and "images_f32" in r["capabilities"]["inputs"]
        assert r["capabilities"]["centroiders"] == ["cog", "tcog"]
        with pytest.raises(DeviceError, match="CONFIG.*pixel_bits"):
            dev.configure(n_valid=4, P=8, pixel_bits=40, pixel_gain=1.0, acc_bits=48, frac_bits=10, out_bits=24)
        st = dev.configure(n_valid=4, P=8, pixel_bits=16, pixel_gain=1.0, acc_bits=48, frac_bits=10, out_bits=24)
        assert st["type"] == "STATUS" and st["state"] == "configured"
        proc = dev.proc
    assert proc.poll() is not None  # the device process ended with the client


def test_version_mismatch_refused_both_ways():
    with DeviceClient(timeout_s=REPLY_GUARD_S, device_args=("--versions", "2")) as dev:
        with pytest.raises(DeviceError, match="VERSION"):
            dev.hello()
    with DeviceClient(timeout_s=REPLY_GUARD_S, transport="tcp") as dev:
        with pytest.raises(DeviceError, match="VERSION"):
            dev.hello(versions=(7,))


def test_frame_before_configure_refused():
    with DeviceClient(timeout_s=REPLY_GUARD_S) as dev:
        dev.hello()
        with pytest.raises(DeviceError, match="STATE"):
            dev.frame(np.zeros((4, 8, 8), np.float32))


# -- fixed point --------------------------------------------------------------------------------
def test_hand_computed_integer_pipeline():
    d = fx.Design(n_valid=1, P=2, pixel_bits=8, pixel_gain=1.0, frac_bits=2)
    d.check()
    img = np.array([[[0, 1], [0, 3]]], np.float32)  # cx = 0.5 px, cy = 0.25 px
    out, flags, _ = fx.pipeline(img, d)
    assert out.tolist() == [2, 1] and flags == 0  # Q2: 0.5 → 2, 0.25 → 1
    d0 = fx.Design(n_valid=2, P=2, pixel_bits=8, pixel_gain=1.0, frac_bits=0)
    d0.check()
    img = np.array([[[0, 1], [0, 3]], [[3, 1], [0, 0]]], np.float32)  # cx = +0.5, −0.5: round half up
    out, _, _ = fx.pipeline(img, d0)
    assert out[:2].tolist() == [1, 0]
    # saturation: pixels, accumulator, output
    d1 = fx.Design(n_valid=1, P=2, pixel_bits=2, pixel_gain=1.0, acc_bits=2, frac_bits=4, out_bits=4)
    d1.check()
    out, flags, _ = fx.pipeline(np.array([[[9, 0], [-1, 9]]], np.float32), d1)
    assert flags & fx.PIX_SAT and flags & fx.PIX_NEG and flags & fx.ACC_SAT
    out, flags, _ = fx.pipeline(np.zeros((1, 2, 2), np.float32), d1)
    assert flags & fx.ZERO_FLUX and out.tolist() == [0, 0]


@pytest.mark.parametrize("bits", [(16, 10), (8, 4)])
@pytest.mark.parametrize("noisy", [False, True])
def test_device_slopes_within_quantisation_bound(sensor, bits, noisy):
    pixel_bits, frac_bits = bits
    d = design_for(sensor, pixel_bits=pixel_bits, frac_bits=frac_bits)
    design = fx.Design(**{k: v for k, v in d.items() if k != "pixel_scale_rad"})
    design.check()
    det = Detector()
    rng = np.random.default_rng(3)
    s = sensor.pixel_scale_rad
    worst = 0.0
    with DeviceClient(timeout_s=REPLY_GUARD_S) as dev:
        dev.hello()
        dev.configure(**d)
        for seed in range(3):
            spots = sensor.spots(turbulent_opd(seed=seed), flux=FLUX).copy()
            frame = det.expose(spots, rng, noise=True, fraction=sensor.illuminated_fraction) if noisy else spots
            words, lsb, flags = dev.frame(frame)
            assert flags & ~fx.ZERO_FLUX == 0, fx.flag_names(flags)
            got = words.astype(np.float64) * lsb * s
            want = sensor.slopes_from_images(frame).astype(np.float64)
            c = sensor.centroids(frame).astype(np.float64)
            bound_px = 2.0 ** -(frac_bits + 1) * 2 + fx.pixel_bound_px(frame, design, c) + 1e-5
            err_px = np.abs(got - want) / s
            assert np.all(err_px <= bound_px), float((err_px - bound_px).max())
            worst = max(worst, float((err_px / bound_px).max()))
    assert worst > 0.05  # the bound is not vacuous


# -- timeout / lifetime -------------------------------------------------------------------------
def test_stopped_device_raises_within_timeout(sensor):
    # a live device's replies are awaited as long as a loaded machine may need; the short timeout
    # under test applies from the moment the device is stopped
    dev = DeviceClient(timeout_s=REPLY_GUARD_S)
    dev.hello()
    dev.configure(**design_for(sensor))
    spots = sensor.spots(turbulent_opd(), flux=FLUX).copy()
    dev.frame(spots)
    proc = dev.proc
    dev.timeout_s = 1.0
    os.kill(proc.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=r"emulated device .*pid \d+.* did not answer FRAME .*timeout_s = 1.0"):
        dev.frame(spots)
    # it waited its timeout, not the set-up's patience (how much longer than 1 s is the machine's load)
    assert 1.0 <= time.monotonic() - t0 < REPLY_GUARD_S
    assert proc.wait(HANG_GUARD_S) is not None  # killed, not orphaned


def test_bridge_stage_raises_and_cleans_up(tmp_path):
    from aosim.stage import RunInfo, StageContext
    from aosim.services.fpga_bridge import FPGABridgeWFS

    P = FPGABridgeWFS.Params(telescope_diameter_m=8.0, pupil_pixels=128, timeout_s=REPLY_GUARD_S)
    run = RunInfo(name="t", run_id="t", seed=1, dt_s=0.002, iterations=5)
    st = FPGABridgeWFS("wfs", P, run)
    st.setup(StageContext(name="wfs", run=run, rng=np.random.default_rng(0), input_specs={}, out_dir=tmp_path))
    st.client.timeout_s = 1.0  # set up with a live device's patience; the stopped device below times out
    proc = st.client.proc
    os.kill(proc.pid, signal.SIGSTOP)
    with pytest.raises(DeviceError, match="did not answer"):
        st.client.frame(st.sensor.spots(np.zeros((128, 128), np.float32)))
    st.finish()
    assert proc.wait(HANG_GUARD_S) is not None


# -- closed loop ----------------------------------------------------------------------------------
def strehl(manifest, tmp_path, *sets, tag=""):
    from aosim.runtime.launcher import launch

    res = launch(
        ROOT / "compose" / manifest,
        tmp_path / f"out{tag}",
        iterations=300,
        single_process=True,
        progress=False,
        overrides=[f"recon.cache_dir={tmp_path / 'cache'}", *sets],
        log=lambda m: None,
    )
    return res.summary["science"]["h"]["strehl"]


def test_closed_loop_strehl_matches_software_wfs(tmp_path):
    s_sw = strehl("scao-8m.toml", tmp_path, tag="sw")
    s_fp = strehl("scao-8m-fpga.toml", tmp_path, tag="fp")
    assert s_sw > 0.75
    assert abs(s_fp - s_sw) < 0.01, (s_sw, s_fp)


def test_narrow_words_lower_strehl(tmp_path):
    poke = "recon.poke_amplitude=4e-7"  # 1/4-px LSB: the default 50 nm poke is below one LSB
    full = strehl("scao-8m-fpga.toml", tmp_path, poke, tag="full")
    frac2 = strehl("scao-8m-fpga.toml", tmp_path, poke, "wfs.frac_bits=2", tag="f2")
    pix4 = strehl("scao-8m-fpga.toml", tmp_path, "wfs.pixel_bits=4", tag="p4")
    assert frac2 < full - 0.004, (full, frac2)
    assert pix4 < full - 0.05, (full, pix4)
