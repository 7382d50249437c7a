"""Bus benchmark: inline Zenoh SHM vs inline TCP (no SHM) vs the runtime's zero-copy lane.

Two real processes (multiprocessing, spawn) per (path, size): a sender and a receiver, each with
its own ``aosim.transport.bus.Bus`` (a Zenoh peer), linked peer-to-peer over an explicit
``tcp/127.0.0.1:<port>`` endpoint with scouting off (``zenoh_config``).

Paths
  shm   inline frame, ``Bus.put(pub, encode_frame(h, a), use_shm=True)``, SHM enabled both ends
  tcp   inline frame, ``Bus.put(..., use_shm=False)``, SHM disabled on both ends
  lane  ``LaneWriter.write(a)`` + a descriptor frame over Zenoh (as the scheduler does);
        the receiver gets a read-only view through ``LaneReader.view(header)``

Per frame the sender takes ``t0 = time.monotonic_ns()`` just before it starts publishing
(make_header + encode + SHM copy / lane write + put), and ``t1`` when ``put`` returns. The
receiver, in Zenoh's callback thread exactly like the runtime's ``Bus.subscribe`` (payload
``to_bytes()`` then ``decode_frame``; or ``LaneReader.view``), takes ``t_cb`` on entry and
``t_ready`` once it holds the decoded numpy array *and* has read and verified 16 elements spread
over the whole array (each frame carries different values there, so a stale or lazy view fails).
For the lane the slot's seqlock is re-checked after the read. Both processes are on one host, so
``CLOCK_MONOTONIC`` is shared and ``t_ready - t0`` is a true cross-process latency.

Columns: "sender" = t1 - t0, split into "prep" (make_header + encode_frame for inline frames; lane
write + make_header + encode of the descriptor for the lane) and "put" (``Bus.put``: the copy into a
Zenoh SHM buffer and the publication); "after prep" = t_ready - t_prep (from the moment the
encoded frame, or for the lane the descriptor of the already written slot, is handed to Bus.put:
publication proper); "after put" = t_ready - t1 (negative when put returns after the receiver is
done: on 2 cores the sending thread is often descheduled inside put); "receiver" = t_ready - t_cb
(to_bytes + decode + verify, or descriptor decode + LaneReader.view + verify + seqlock check).

Latency: lockstep ping-pong (the receiver acks each frame on a reply key; the next frame is sent
only after the ack), warm-up frames dropped. Throughput: the sender streams back to back with at
most ``--window`` frames un-acked; MB/s = 1e6 bytes/s from the first publication to the last ack.

  .venv/bin/python bench/bus_bench.py            # full run (< 3 min)
  .venv/bin/python bench/bus_bench.py --quick    # short run
  .venv/bin/python bench/bus_bench.py --sizes 4K,64K,1M --paths shm,lane --json out.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import queue
import resource
import sys
import threading
import time
import traceback

KEY_DATA = ("bench", "data")
KEY_ACK = ("bench", "ack")
KEY_CTL = ("bench", "ctl")
N_PROBE = 16  # elements read and verified per frame

SIZES_DEFAULT = "4K,16K,32K,64K,128K,256K,512K,1M,16M,64M"
SIZES_QUICK = "4K,64K,256K,1M,16M,64M"
PATHS = ("shm", "tcp", "lane")


def parse_size(s: str) -> int:
    s = s.strip().upper().removesuffix("IB").removesuffix("B")
    mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
    if s and s[-1] in mult:
        return int(float(s[:-1]) * mult[s[-1]])
    return int(s)


def fmt_size(n: int) -> str:
    for unit, m in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= m and n % m == 0:
            return f"{n // m} {unit}"
    return f"{n} B"


def maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def probe_indices(n_elems: int):
    import numpy as np

    return np.unique(np.linspace(0, n_elems - 1, N_PROBE).astype(np.int64))


def expected_values(seq: int, nidx: int):
    import numpy as np

    # exact in float32 (< 2**24 for any realistic run)
    return np.arange(nidx, dtype=np.float32) + np.float32(1 + (seq * 7) % 1_000_000)


# --------------------------------------------------------------------------------------- receiver
def receiver_main(path: str, endpoint: str, run_id: str, ready_q) -> None:
    import numpy as np
    from aosim.transport import frames
    from aosim.transport.bus import Bus
    from aosim.transport.lane import LaneReader

    bus = None
    sub = None
    try:
        bus = Bus(run_id, listen=[endpoint], connect=[], shm=(path != "tcp"), shm_pool_bytes=1 << 20)
        ack_pub = bus.publisher(*KEY_ACK)
        readers: dict[str, LaneReader] = {}
        idx_cache: dict[int, np.ndarray] = {}
        done = threading.Event()

        def handle(payload) -> None:
            t_cb = time.monotonic_ns()
            shm = payload.as_shm() is not None if hasattr(payload, "as_shm") else False
            data = payload.to_bytes()  # what Bus.subscribe hands a callback
            header, arr = frames.decode_frame(data)
            seq = header.iteration
            ok = True
            err = None
            lane = header.lane
            if lane is not None:
                r = readers.get(lane["segment"])
                if r is None:
                    for old in readers.values():
                        old.close()
                    readers.clear()
                    r = readers[lane["segment"]] = LaneReader(lane["segment"], lane["nbytes"], header.meta["slots"])
                arr = r.view(header)
            n = arr.size
            idx = idx_cache.get(n)
            if idx is None:
                idx = idx_cache[n] = probe_indices(n)
            got = arr.reshape(-1)[idx]  # touches N_PROBE pages spread over the array
            if not np.array_equal(got, expected_values(seq, idx.size)):
                ok, err = False, f"content mismatch at frame {seq}"
            if lane is not None:
                try:
                    r.check(lane["slot"], lane["seq"])
                except Exception as exc:  # StaleSlotError: the writer lapped us
                    ok, err = False, str(exc)
            t_ready = time.monotonic_ns()
            del arr, got, data
            bus.publish_msg(
                ack_pub,
                {
                    "seq": seq,
                    "t0": header.meta["t0"],
                    "t_cb": t_cb,
                    "t_ready": t_ready,
                    "shm": shm,
                    "ok": ok,
                    "err": err,
                    "rss": maxrss_mib(),
                },
            )

        def on_sample(sample):
            try:
                handle(sample.payload)
            except Exception as exc:  # never let an exception vanish inside Zenoh's thread
                bus.publish_msg(ack_pub, {"seq": -2, "ok": False, "err": f"{type(exc).__name__}: {exc}"})

        def on_ctl(sample):
            msg = json.loads(sample.payload.to_bytes())
            if msg.get("type") == "ping":
                bus.publish_msg(ack_pub, {"seq": -1, "pong": msg.get("n")})
            elif msg.get("type") == "bye":
                done.set()

        sub = bus.session.declare_subscriber(bus.key(*KEY_DATA), on_sample)
        ctl = bus.session.declare_subscriber(bus.key(*KEY_CTL), on_ctl)
        bus._closers.extend([sub, ctl])  # Bus.close undeclares them (hang-at-exit otherwise)
        ready_q.put(("receiver", "listening"))
        if not done.wait(300):
            raise TimeoutError("receiver: no 'bye' within 300 s")
        for r in readers.values():
            r.close()
        ready_q.put(("receiver_rss", maxrss_mib()))
    except BaseException:
        ready_q.put(("receiver_error", traceback.format_exc()))
    finally:
        if bus is not None:
            bus.close()


# ----------------------------------------------------------------------------------------- sender
def sender_main(
    path: str, endpoint: str, run_id: str, nbytes: int, n_lat: int, n_warm: int, n_tp: int, window: int, result_q
) -> None:
    import numpy as np
    from aosim.transport import frames
    from aosim.transport.bus import Bus
    from aosim.transport.lane import LaneWriter

    bus = None
    lane = None
    try:
        n_elems = nbytes // 4
        shape = (n_elems,) if n_elems < 1024 or n_elems % 1024 else (n_elems // 1024, 1024)
        # pool: window frames in flight + slack (Bus.put blocks forever if a frame exceeds the pool)
        frame_bytes = nbytes + 4096
        pool = max(4 << 20, (window + 2) * frame_bytes)
        bus = Bus(run_id, listen=[], connect=[endpoint], shm=(path != "tcp"), shm_pool_bytes=pool)
        pub = bus.publisher(*KEY_DATA)
        ctl_pub = bus.session.declare_publisher(bus.key(*KEY_CTL))
        bus._closers.append(ctl_pub)

        cond = threading.Condition()
        acks: dict[int, dict] = {}
        pongs: list = []
        errors: list[str] = []

        def on_ack(data: bytes) -> None:
            import msgpack

            msg = msgpack.unpackb(data, raw=False)
            with cond:
                if msg["seq"] == -1:
                    pongs.append(msg)
                else:
                    if not msg.get("ok", True):
                        errors.append(msg.get("err") or "?")
                    acks[msg["seq"]] = msg
                cond.notify_all()

        bus.subscribe(on_ack, *KEY_ACK)

        # handshake: ping until the receiver answers (its subscribers are declared by then)
        t_hs = time.monotonic()
        n = 0
        while True:
            ctl_pub.put(json.dumps({"type": "ping", "n": n}))
            n += 1
            with cond:
                if cond.wait_for(lambda: pongs, timeout=0.05):
                    break
            if time.monotonic() - t_hs > 30:
                raise TimeoutError("sender: receiver did not answer pings within 30 s")

        rng = np.random.default_rng(nbytes)
        src = rng.standard_normal(n_elems, dtype=np.float32).reshape(shape)
        flat = src.reshape(-1)
        idx = probe_indices(n_elems)
        slots = window + 2
        if path == "lane":
            lane = LaneWriter(f"aosim-bench-{os.getpid()}-{nbytes}", nbytes, slots)
        use_shm = path == "shm"
        run_id_ = bus.run_id

        def publish(seq: int) -> tuple[int, int, int]:
            flat[idx] = expected_values(seq, idx.size)  # frame-specific probe values
            t0 = time.monotonic_ns()
            if lane is not None:
                slot, lseq, off = lane.write(src)
                h = frames.make_header(
                    run_id_,
                    "bench",
                    "out",
                    seq,
                    0.0,
                    src,
                    meta={"t0": t0, "slots": slots},
                    lane={"segment": lane.name, "slot": slot, "seq": lseq, "offset": off, "nbytes": nbytes},
                )
                data = frames.encode_frame(h, None)
                t_enc = time.monotonic_ns()
                bus.put(pub, data, use_shm=False)  # as scheduler._publish
            else:
                h = frames.make_header(run_id_, "bench", "out", seq, 0.0, src, meta={"t0": t0})
                data = frames.encode_frame(h, src)
                t_enc = time.monotonic_ns()
                bus.put(pub, data, use_shm=use_shm)
            t1 = time.monotonic_ns()
            return t0, t_enc, t1

        def wait_ack(seq: int, timeout: float = 60.0) -> dict:
            with cond:
                if not cond.wait_for(lambda: seq in acks or errors, timeout=timeout):
                    raise TimeoutError(f"no ack for frame {seq} within {timeout} s")
                if errors:
                    raise RuntimeError("receiver reported: " + errors[0])
                return acks[seq]

        # ---- latency, lockstep
        lat = []
        for seq in range(n_warm + n_lat):
            t0, t_enc, t1 = publish(seq)
            a = wait_ack(seq)
            if seq >= n_warm:
                lat.append(
                    {
                        "e2e": a["t_ready"] - t0,
                        "send": t1 - t0,
                        "encode": t_enc - t0,
                        "deliver": a["t_ready"] - t1,
                        "handoff": a["t_ready"] - t_enc,
                        "put": t1 - t_enc,
                        "recv": a["t_ready"] - a["t_cb"],
                        "cb": a["t_cb"] - t0,
                        "shm": a["shm"],
                    }
                )
        # ---- throughput, streaming with a window
        base = n_warm + n_lat
        t_start = time.monotonic_ns()
        for i in range(n_tp):
            seq = base + i
            if i >= window:
                wait_ack(seq - window)
            publish(seq)
        last = wait_ack(base + n_tp - 1)
        t_end = last["t_ready"]
        with cond:
            tp_ok = all((base + i) in acks for i in range(n_tp))
        recv_rss = max(a.get("rss", 0.0) for a in acks.values())

        def q(key: str, p: float) -> float:
            v = sorted(x[key] for x in lat)
            return v[min(len(v) - 1, int(round(p * (len(v) - 1))))] / 1e6

        result = {
            "path": path,
            "nbytes": nbytes,
            "n_lat": len(lat),
            "n_tp": n_tp,
            "window": window,
            "e2e_med_ms": q("e2e", 0.5),
            "e2e_p90_ms": q("e2e", 0.9),
            "send_med_ms": q("send", 0.5),
            "send_p90_ms": q("send", 0.9),
            "encode_med_ms": q("encode", 0.5),
            "put_med_ms": q("put", 0.5),
            "recv_med_ms": q("recv", 0.5),
            "cb_med_ms": q("cb", 0.5),
            "deliver_med_ms": q("deliver", 0.5),
            "deliver_p90_ms": q("deliver", 0.9),
            "handoff_med_ms": q("handoff", 0.5),
            "handoff_p90_ms": q("handoff", 0.9),
            "shm_frac": sum(1 for x in lat if x["shm"]) / len(lat),
            "tp_MBps": nbytes * n_tp / ((t_end - t_start) / 1e9) / 1e6,
            "tp_fps": n_tp / ((t_end - t_start) / 1e9),
            "tp_complete": tp_ok,
            "errors": errors[:3],
            "sender_rss_mib": maxrss_mib(),
            "receiver_rss_mib": recv_rss,
        }
        ctl_pub.put(json.dumps({"type": "bye"}))
        time.sleep(0.05)
        result_q.put(("result", result))
    except BaseException:
        result_q.put(("sender_error", traceback.format_exc()))
        try:
            ctl_pub.put(json.dumps({"type": "bye"}))
        except Exception:
            pass
    finally:
        if lane is not None:
            lane.close()
        if bus is not None:
            bus.close()


# ------------------------------------------------------------------------------------- orchestrator
def frame_counts(nbytes: int, quick: bool) -> tuple[int, int, int]:
    """(n_lat, n_tp) sized so each (path, size) takes ~1 s or less even over TCP."""
    if nbytes <= (256 << 10):
        n_lat, n_tp = 400, 1500
    elif nbytes <= (1 << 20):
        n_lat, n_tp = 200, 400
    elif nbytes <= (16 << 20):
        n_lat, n_tp = 50, 40
    else:
        n_lat, n_tp = 20, 12
    if quick:
        n_lat, n_tp = max(10, n_lat // 4), max(8, n_tp // 4)
    return n_lat, n_tp


def run_pair(ctx, path: str, nbytes: int, quick: bool, window: int, timeout_s: float) -> dict:
    from aosim.transport.bus import free_ports

    port = free_ports(1)[0]
    endpoint = f"tcp/127.0.0.1:{port}"
    run_id = f"bench{os.getpid()}{path}{nbytes}"
    n_lat, n_tp = frame_counts(nbytes, quick)
    # warm-up: at least one full lap of the lane ring (first writes fault fresh /dev/shm pages)
    n_warm = max(window + 4, n_lat // 10)
    q = ctx.Queue()
    rx = ctx.Process(target=receiver_main, args=(path, endpoint, run_id, q), daemon=True)
    rx.start()
    # wait until the receiver listens (the sender's connect would retry anyway)
    deadline = time.monotonic() + 60
    while True:
        try:
            m = q.get(timeout=max(0.1, deadline - time.monotonic()))
        except queue.Empty:
            raise TimeoutError(f"{path} {nbytes}: receiver did not start")
        if m[0] == "receiver":
            break
        if m[0] == "receiver_error":
            raise RuntimeError(m[1])
    tx = ctx.Process(
        target=sender_main, args=(path, endpoint, run_id, nbytes, n_lat, n_warm, n_tp, window, q), daemon=True
    )
    tx.start()
    result, errs = None, []
    deadline = time.monotonic() + timeout_s
    while result is None and not errs:
        try:
            m = q.get(timeout=max(0.1, deadline - time.monotonic()))
        except queue.Empty:
            errs.append(f"timed out after {timeout_s:.0f} s")
            break
        if m[0] == "result":
            result = m[1]
        elif m[0].endswith("_error"):
            errs.append(f"{m[0]}: {m[1]}")
    for p in (tx, rx):
        p.join(timeout=10)
        if p.is_alive():
            p.kill()
            p.join()
    if result is None:
        return {"path": path, "nbytes": nbytes, "failed": "; ".join(errs)}
    return result


def print_table(results: list[dict], file=sys.stdout) -> None:
    hdr = (
        "| path | size | e2e median ms | e2e p90 ms | sender ms (prep + put) | after prep ms (med / p90) | after put ms (med / p90) "
        "| receiver ms | via Zenoh SHM | stream MB/s | stream frames/s | peak RSS tx / rx MiB |"
    )
    print(hdr, file=file)
    print("|---" * (hdr.count("|") - 1) + "|", file=file)
    for r in results:
        if "failed" in r:
            print(f"| {r['path']} | {fmt_size(r['nbytes'])} | FAILED: {r['failed'][:200]!r} |||||||||", file=file)
            continue
        bad = "" if not r["errors"] and r["tp_complete"] else " (ERRORS: " + "; ".join(r["errors"]) + ")"
        print(
            f"| {r['path']} | {fmt_size(r['nbytes'])} | {r['e2e_med_ms']:.3f} | {r['e2e_p90_ms']:.3f} | "
            f"{r['send_med_ms']:.3f} ({r['encode_med_ms']:.3f}+{r['put_med_ms']:.3f}) | "
            f"{r['handoff_med_ms']:.3f} / {r['handoff_p90_ms']:.3f} | "
            f"{r['deliver_med_ms']:.3f} / {r['deliver_p90_ms']:.3f} | {r['recv_med_ms']:.3f} | "
            f"{r['shm_frac'] * 100:.0f} % | {r['tp_MBps']:.0f} | {r['tp_fps']:.0f} | "
            f"{r['sender_rss_mib']:.0f} / {r['receiver_rss_mib']:.0f}{bad} |",
            file=file,
        )


def crossover(results: list[dict], a: str = "shm", b: str = "lane", key: str = "e2e_med_ms") -> str:
    by = {(r["path"], r["nbytes"]): r for r in results if "failed" not in r}
    sizes = sorted({n for (p, n) in by if (a, n) in by and (b, n) in by})
    if not sizes:
        return "no sizes measured on both paths"
    rows = []
    first_win = None
    for n in sizes:
        va, vb = by[(a, n)][key], by[(b, n)][key]
        rows.append(f"{fmt_size(n)}: {a} {va:.3f} / {b} {vb:.3f} ms ({va / vb:.2f}x)")
    # smallest size from which the lane wins at every larger measured size
    for i, n in enumerate(sizes):
        if all(by[(b, m)][key] < by[(a, m)][key] for m in sizes[i:]):
            first_win = n
            break
    if first_win is None:
        verdict = f"{b} never beats {a} on {key} at every larger size"
    elif first_win == sizes[0]:
        verdict = f"{b} beats {a} already at the smallest size measured ({fmt_size(first_win)})"
    else:
        prev = sizes[sizes.index(first_win) - 1]
        verdict = f"{b} beats {a} from {fmt_size(first_win)} on (not at {fmt_size(prev)})"
    return verdict + "\n  " + "\n  ".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer sizes and frames (~30 s)")
    ap.add_argument("--sizes", help=f"comma-separated sizes (default {SIZES_DEFAULT}; quick {SIZES_QUICK})")
    ap.add_argument("--paths", default=",".join(PATHS), help="comma-separated subset of shm,tcp,lane")
    ap.add_argument("--window", type=int, default=4, help="frames in flight when streaming (default 4)")
    ap.add_argument("--timeout", type=float, default=120.0, help="per (path, size) pair timeout, s")
    ap.add_argument("--json", help="also write the raw results here")
    args = ap.parse_args(argv)
    sizes = [parse_size(s) for s in (args.sizes or (SIZES_QUICK if args.quick else SIZES_DEFAULT)).split(",")]
    paths = [p.strip() for p in args.paths.split(",")]
    for p in paths:
        if p not in PATHS:
            ap.error(f"unknown path {p!r}")
    for n in sizes:
        if n % 4096:
            ap.error(f"size {n} is not a multiple of 4 KiB")
    # the runtime's launcher starts its workers with MALLOC_ARENA_MAX=2: do the same
    os.environ.setdefault("MALLOC_ARENA_MAX", "2")
    ctx = mp.get_context("spawn")
    results = []
    load0 = os.getloadavg()
    t_all = time.monotonic()
    for n in sorted(sizes):
        for p in paths:
            t = time.monotonic()
            r = run_pair(ctx, p, n, args.quick, args.window, args.timeout)
            results.append(r)
            state = (
                "FAILED " + r["failed"][:300]
                if "failed" in r
                else (f"e2e {r['e2e_med_ms']:.3f} ms, {r['tp_MBps']:.0f} MB/s")
            )
            print(f"  {p:4s} {fmt_size(n):>8s}: {state}  [{time.monotonic() - t:.1f} s]", file=sys.stderr, flush=True)
    print(
        f"\nbus_bench: {len(results)} pairs in {time.monotonic() - t_all:.1f} s, window {args.window}, "
        f"MALLOC_ARENA_MAX={os.environ.get('MALLOC_ARENA_MAX')}, nproc {os.cpu_count()}, "
        f"load average before {load0[0]:.2f} / after {os.getloadavg()[0]:.2f}\n"
    )
    print_table(results)
    if "shm" in paths and "lane" in paths:
        print("\ncrossover (e2e median, lane vs inline SHM):\n  " + crossover(results))
        print("crossover (sender cost, lane vs inline SHM):\n  " + crossover(results, key="send_med_ms"))
    if "tcp" in paths and "lane" in paths:
        print("crossover (e2e median, lane vs inline TCP):\n  " + crossover(results, a="tcp"))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0 if all("failed" not in r and not r["errors"] and r["tp_complete"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
