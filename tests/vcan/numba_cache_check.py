"""Prove that numba machine code cached on the host loads in the vcan guest without recompiling.

`fill` (on the host) compiles a tiny @njit(cache=True) function into NUMBA_CACHE_DIR; `verify` (in the
guest, through tests/vcan-vm) calls it and fails unless it came from that cache. Both sides need
NUMBA_CPU_NAME=generic so the cached code is portable between the host CPU and QEMU's emulated one.
"""
import os
import sys
import time
from pathlib import Path

from numba import njit


@njit(cache=True)
def load_transfer_ratio(wheel_loads_n):
    """Lateral load-transfer ratio (right - left) / total of a car's four wheel loads [FL, FR, RL, RR]."""
    left = wheel_loads_n[0] + wheel_loads_n[2]
    right = wheel_loads_n[1] + wheel_loads_n[3]
    return (right - left) / (right + left)


def environment_problem() -> str | None:
    """What in the environment stops the cache from being shared, or None."""
    if os.environ.get("NUMBA_CPU_NAME") != "generic":
        return "NUMBA_CPU_NAME must be 'generic' (portable machine code)"
    if not os.environ.get("NUMBA_CACHE_DIR"):
        return "NUMBA_CACHE_DIR must name the cache directory shared with the guest"
    return None


def main(argv: list[str]) -> int:
    """Command line: numba_cache_check.py fill|verify."""
    if len(argv) != 1 or argv[0] not in {"fill", "verify"}:
        print("usage: numba_cache_check.py fill|verify", file=sys.stderr)
        return 2
    mode = argv[0]
    if problem := environment_problem():
        print(f"numba cache check: {problem}", file=sys.stderr)
        return 2
    import numpy as np

    start = time.perf_counter()
    ratio = load_transfer_ratio(np.array([2000.0, 3000.0, 2000.0, 3000.0]))
    call_s = time.perf_counter() - start
    hits = sum(load_transfer_ratio.stats.cache_hits.values())
    misses = sum(load_transfer_ratio.stats.cache_misses.values())
    cache_dir = Path(load_transfer_ratio.stats.cache_path)
    indexes = list(cache_dir.glob(f"{Path(__file__).stem}.load_transfer_ratio-*.nbi"))
    print(f"numba cache {mode}: ratio {ratio:.3f}, first call {call_s:.2f} s, "
          f"cache hits {hits}, misses {misses}, cache {cache_dir}")
    if abs(ratio - 0.2) > 1e-12:
        print("numba cache check: wrong result from the compiled function", file=sys.stderr)
        return 1
    if mode == "fill":
        ok = bool(indexes) and hits + misses == 1
    else:
        ok = hits == 1 and misses == 0
    if not ok:
        what = "no cache index was written" if mode == "fill" else "the function was recompiled, not loaded"
        print(f"numba cache check ({mode}): {what}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
