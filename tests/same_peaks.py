"""One check that two closed-loop runs gave the same peaks: a batched lane against its single run, a user's
controller against the built-in law it rewrites (tests/rig/control/)."""
import pytest

PEAKS = ("peak_roll_rad", "peak_roll_rate_radps", "peak_abs_ltr", "peak_ay_mps2", "speed_lost_mps",
         "peak_brake_torque_Nm", "min_slip_ratio", "peak_roll_est_error_rad", "two_wheel_lift_time_s")


def assert_same_peaks(got, want, rel=1e-9):
    """Every peak of PEAKS equal within rel (a lift time: both None, or equal)."""
    for key in PEAKS:
        if want[key] is None or got[key] is None:
            assert got[key] is want[key] is None, key
        else:
            assert got[key] == pytest.approx(want[key], rel=rel, abs=1e-15), key
