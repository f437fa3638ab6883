"""Benchmark: vectorised DBC decoding vs cantools frame by frame, and the banded DTW of the ISO rating.

    .venv/bin/python bench/bench_decode.py [--frames 200000]

1. Decoding: the same frames (IMU_GYRO and WHEEL_SPEED with valid counters and CRCs) decoded by
   cantools one by one (the baseline) and by validation.decode, with and without the E2E checks
   (firmware_proto.e2e.crc_ok per frame in the baseline; the checked decoder runs the whole E2E receive
   machine: check status, supervision, timeouts, gaps); both results are checked equal.
2. DTW: the ISO/TS 18571 rating of a 10 s channel at 1 kHz (10,000 samples, Sakoe-Chiba band
   of 10 % = 1,000 samples) against a naive full-matrix DTW (compiled too, O(N^2) time and
   memory) measured at smaller sizes and extrapolated by N^2.
3. The rating of a 100,000-sample channel with the 10 % band (10,000 samples), time and extra
   memory (peak RSS of a child process over one that only loaded the signals), against the
   step-table warp it replaced, in the same run: with its old 2,000-sample cap (the full 10 %
   band would need a 2 GB step table), and the two agreeing at that cap.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numba
import numpy as np

import firmware_proto
from firmware_proto import e2e
from firmware_proto.codec import Codec
from validation import iso18571
from validation.decode import LogDecoder, MessageDecoder, e2e_crc
from validation.logs import CanLog, FrameArrays


def frames_for(codec: Codec, name: str, n: int, rng) -> np.ndarray:
    """(n, 8) payloads of frame `name`: random signal bits, rolling counter, valid CRC."""
    spec = codec.spec(name)
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    data[:, spec.length:] = 0
    data[:, 1] = (data[:, 1] & 0xF0) | (np.arange(n) % 16).astype(np.uint8)
    data[:, 0] = e2e_crc(data, spec.length, spec.data_id)
    for i in rng.choice(n, 200, replace=False):  # the vectorised CRC agrees with firmware_proto.e2e
        assert e2e.crc_ok(bytes(data[i, :spec.length]), spec.data_id)
    return data


def best_of(fn, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def bench_decode(n: int) -> None:
    rng = np.random.default_rng(0)
    db = firmware_proto.database()
    codec = Codec(db)
    names = ("IMU_GYRO", "WHEEL_SPEED")
    data = {name: frames_for(codec, name, n // 2, rng) for name in names}
    messages = {name: db.get_message_by_name(name) for name in names}
    payloads = {name: [bytes(row[:messages[name].length]) for row in data[name]] for name in names}

    def cantools_decode():
        return {name: [messages[name].decode(p, decode_choices=False) for p in payloads[name]] for name in names}

    def cantools_checked():
        out = {}
        for name in names:
            data_id = codec.spec(name).data_id
            out[name] = [messages[name].decode(p, decode_choices=False) for p in payloads[name]
                         if e2e.crc_ok(p, data_id)]
        return out

    decoders = {name: MessageDecoder(messages[name]) for name in names}

    def vector_decode():
        return {name: decoders[name].decode(data[name]) for name in names}

    t_s = np.arange(n // 2) * 1e-3
    log = CanLog("bench", {messages[name].frame_id: FrameArrays(
        messages[name].frame_id, t_s, data[name], np.full(n // 2, messages[name].length, np.uint8),
        np.ones(n // 2, bool)) for name in names}, {})
    log_decoder = LogDecoder(db)
    log_decoder.decode(log)  # compile the counter check

    def vector_checked():
        return log_decoder.decode(log)

    ref = cantools_decode()
    vec = vector_decode()
    checked = vector_checked()
    for name in names:
        for sig in ref[name][0]:
            a = np.array([d[sig] for d in ref[name]])
            assert np.allclose(vec[name][sig], a, rtol=0, atol=1e-12), (name, sig)
            if sig not in ("crc", "counter"):  # the first two take the supervision from NODATA to VALID
                assert np.allclose(checked[name][sig], a[2:], rtol=0, atol=1e-12), (name, sig)
        assert checked[name].t_s.size == n // 2 - 2, checked[name].dropped

    t_ct = best_of(cantools_decode, 1)
    t_ctc = best_of(cantools_checked, 1)
    t_v = best_of(vector_decode)
    t_vc = best_of(vector_checked)
    print(f"decoding {n} frames ({', '.join(names)}), results checked equal:")
    print(f"  cantools, frame by frame            {n / t_ct / 1e6:8.3f} M frames/s   (baseline)")
    print(f"  vectorised (numpy words)            {n / t_v / 1e6:8.3f} M frames/s   x{t_ct / t_v:.0f} the baseline")
    print(f"  cantools + e2e.crc_ok per frame     {n / t_ctc / 1e6:8.3f} M frames/s   (baseline with checks)")
    print(f"  vectorised + CRC, range, counter    {n / t_vc / 1e6:8.3f} M frames/s   x{t_ctc / t_vc:.0f} the checked baseline")


@numba.njit(cache=True)
def naive_dtw(x, y):
    """Full-matrix DTW distance (squared differences, symmetric steps): O(N^2) time and memory."""
    n, m = x.size, y.size
    d = np.full((n + 1, m + 1), np.inf)
    d[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            c = (x[i - 1] - y[j - 1]) ** 2
            d[i, j] = c + min(d[i - 1, j - 1], d[i - 1, j], d[i, j - 1])
    return d[n, m]


def bench_dtw() -> None:
    t = np.arange(10_000) * 1e-3
    ref = np.sin(2 * np.pi * 0.6 * t) * np.exp(-0.15 * t) + 0.2 * np.sin(2 * np.pi * 3.1 * t)
    sim = 1.04 * np.interp(t - 0.012, t, ref)
    p = iso18571.IsoParams()
    iso18571.rate(ref[:100], sim[:100], 1e-3, p)  # compile
    t_rate = best_of(lambda: iso18571.rate(ref, sim, 1e-3, p))
    r = iso18571.rate(ref, sim, 1e-3, p)
    band = r.band_samples
    mem_band = r.n_samples * (2 * band + 1) / 1e6
    naive_dtw(ref[:50], sim[:50])
    sizes = (1000, 2000, 4000)
    times = [best_of(lambda k=k: naive_dtw(ref[:k], sim[:k]), 1) for k in sizes]
    per_cell = times[-1] / sizes[-1] ** 2
    t_naive_10k = per_cell * 1e8
    print(f"ISO/TS 18571 rating of a 10 s channel at 1 kHz ({r.n_samples} samples):")
    print(f"  whole rating (corridor, phase, banded DTW, slope): {t_rate * 1e3:.0f} ms; "
          f"band +/-{band} samples ({band / 1000:.2f} s; a step table would be {mem_band:.0f} MB, the path sums "
          f"need {6 * 8 * r.n_samples / 1e6:.1f} MB); R = {r.overall:.3f}")
    for k, tk in zip(sizes, times):
        print(f"  naive full-matrix DTW, N = {k:5d}: {tk * 1e3:8.1f} ms, matrix {8 * (k + 1) ** 2 / 1e6:6.0f} MB")
    print(f"  naive at N = 10000 (extrapolated by N^2): {t_naive_10k:.2f} s and {8 * 10001 ** 2 / 1e6:.0f} MB; "
          f"the whole banded rating is x{t_naive_10k / t_rate:.1f} faster")


def _signals(n: int, slow: bool = False):
    """The 10 s channel's content (0.6 and 3.1 Hz) over n samples at 1 kHz; `slow`: ten times slower
    (0.06 Hz, heavily oversampled: most cells of the band cost little, so little is pruned; the worst case)."""
    t = np.arange(n) * 1e-3
    f = 0.1 if slow else 1.0
    ref = np.sin(2 * np.pi * 0.6 * f * t) * np.exp(-0.15 * f * t) + 0.2 * np.sin(2 * np.pi * 3.1 * f * t)
    ref = ref + 0.3 * np.sin(2 * np.pi * 0.05 * t)  # and a slow drift, so the 100 s do not die away
    rng = np.random.default_rng(1)
    return ref, 1.04 * np.interp(t - 0.012, t, ref) + 0.01 * rng.normal(size=n)


def _child(mode: str, n: int) -> None:
    """One measurement in this (fresh) process; prints {seconds, maxrss_kb, value} as JSON."""
    ref, sim = _signals(n, slow=mode.endswith("-slow"))
    mode = mode.removesuffix("-slow")
    small = _signals(200)
    iso18571.rate(*small, 1e-3)  # compile (cached) outside the measurement
    iso18571.magnitude_error_by_path(*small, 20)
    value, t_s = None, 0.0
    if mode == "rate":
        t = time.perf_counter()
        r = iso18571.rate(ref, sim, 1e-3)
        t_s, value = time.perf_counter() - t, [r.overall, r.band_samples, r.e_magnitude]
    elif mode in ("path-capped", "sums-capped"):
        fn = iso18571.magnitude_error_by_path if mode == "path-capped" else iso18571.magnitude_error
        t = time.perf_counter()
        value = fn(ref, sim, 2000)
        t_s = time.perf_counter() - t
    print(json.dumps({"seconds": t_s, "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                      "value": value}))


def _run_child(mode: str, n: int) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", mode, "--n", str(n)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_rating_100k(n: int = 100_000) -> None:
    base = _run_child("none", n)
    rate = _run_child("rate", n)
    old = _run_child("path-capped", n)
    new_capped = _run_child("sums-capped", n)
    slow = _run_child("rate-slow", n)
    extra = lambda r: (r["maxrss_kb"] - base["maxrss_kb"]) / 1024  # noqa: E731
    overall, band, e_m = rate["value"]
    print(f"ISO/TS 18571 rating of a {n}-sample channel (1 kHz, 100 s):")
    print(f"  whole rating, 10 % band (+/-{band} samples): {rate['seconds']:.2f} s, {extra(rate):.0f} MB extra "
          f"peak RSS; R = {overall:.3f}, e_M = {e_m:.4f}")
    print(f"  baseline, step-table warp capped at +/-2000 (the old default): {old['seconds']:.2f} s, "
          f"{extra(old):.0f} MB extra  (ratio: the 10 % rating takes x{rate['seconds'] / old['seconds']:.2f} "
          f"its time, x{extra(rate) / max(extra(old), 1e-9):.3f} its memory)")
    print(f"  path sums at the same +/-2000 band: {new_capped['seconds']:.2f} s (x{new_capped['seconds'] / old['seconds']:.2f}); "
          f"e_M {new_capped['value']:.6f} vs {old['value']:.6f} from the step table")
    print(f"  worst case, the same signal ten times slower (little to prune): {slow['seconds']:.2f} s, "
          f"{extra(slow):.0f} MB extra (x{slow['seconds'] / old['seconds']:.2f} the baseline's time)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=100_000, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child, args.n)
        return
    bench_decode(args.frames)
    bench_dtw()
    bench_rating_100k()


if __name__ == "__main__":
    main()
