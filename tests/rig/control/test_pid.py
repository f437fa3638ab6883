"""PID: parallel form, activation threshold, derivative on the measurement, anti-windup, limits."""
import math

import pytest

from rig.control.pid import Pid, PidGains

DT = 1e-3


def run(pid: Pid, signal, dt=DT):
    return [pid.update(y, dt) for y in signal]


def test_inactive_below_threshold_gives_zero():
    pid = Pid(PidGains(kp=100.0, ki=50.0, kd=5.0, threshold=0.5))
    out = run(pid, [0.1 + 0.3 * k / 1000 for k in range(1000)])  # rising, but below the threshold
    assert max(out) == 0.0


def test_proportional_and_integral_in_parallel_form():
    gains = PidGains(kp=10.0, ki=4.0, kd=0.0, threshold=0.5)
    pid = Pid(gains)
    out = run(pid, [0.7] * 1000)  # error 0.2 for 1 s
    assert out[0] == pytest.approx(10.0 * 0.2 + 4.0 * 0.2 * DT)
    assert out[-1] == pytest.approx(10.0 * 0.2 + 4.0 * 0.2 * 1.0, rel=1e-9)


def test_derivative_acts_on_measurement_without_kick_at_activation():
    gains = PidGains(kp=1.0, ki=0.0, kd=0.5, threshold=0.5, derivative_filter_n=10.0)
    pid = Pid(gains)
    ramp = [0.4 + 2.0 * k * DT for k in range(200)]  # slope 2/s, crosses 0.5 at 50 ms
    out = run(pid, ramp)
    first_active = next(i for i, y in enumerate(ramp) if y > 0.5)
    # The filter (tau = 0.05 s) settled on the slope before activation: D = kd * 2 right away, no step.
    tau = gains.derivative_filter_tau_s
    settled = 1.0 - math.exp(-first_active * DT / tau)
    expected = 1.0 * (ramp[first_active] - 0.5) + 0.5 * 2.0 * settled
    assert out[first_active] == pytest.approx(expected, rel=0.05)
    assert out[first_active] < 1.1  # no derivative kick (a step of the error would give a large spike)


def test_derivative_filter_smooths_a_step_in_measurement():
    gains = PidGains(kp=1.0, ki=0.0, kd=0.1, threshold=0.0, derivative_filter_n=10.0)
    pid = Pid(gains)
    out = run(pid, [0.1] * 10 + [0.2] * 10)
    unfiltered_spike = 0.1 * 0.1 / DT
    assert out[10] < 0.2 * unfiltered_spike + 0.2
    assert out[10] > 0.2


def test_output_limits_hold():
    pid = Pid(PidGains(kp=1e4, ki=1e4, kd=100.0, threshold=0.0, output_max=3000.0))
    out = run(pid, [1.0 + 0.5 * math.sin(k * 0.05) for k in range(3000)])
    assert max(out) == 3000.0 and min(out) >= 0.0


def test_anti_windup_releases_saturation_at_once():
    gains = PidGains(kp=100.0, ki=1000.0, kd=0.0, threshold=0.0, output_max=50.0)
    pid = Pid(gains)
    run(pid, [1.0] * 5000)  # 5 s deep in saturation: a plain integrator would hold 5000
    assert pid.state.integral <= gains.output_max
    out = run(pid, [0.05] * 5)  # error drops: output must leave saturation on the next step
    naive_integral = 1000.0 * 1.0 * 5.0
    assert out[0] < gains.output_max
    assert naive_integral + 100.0 * 0.05 > gains.output_max  # the case a windup would have kept saturated


def test_integral_bleeds_while_inactive():
    gains = PidGains(kp=0.0, ki=100.0, kd=0.0, threshold=0.5, integral_bleed_tau_s=0.1)
    pid = Pid(gains)
    run(pid, [0.6] * 1000)
    held = pid.state.integral
    out = run(pid, [0.2] * 300)  # 3 tau below the threshold
    assert out[-1] == pytest.approx(held * math.exp(-3.0), rel=1e-6)


def test_reset_forgets_state():
    pid = Pid(PidGains(kp=1.0, ki=1.0, kd=0.1, threshold=0.0))
    run(pid, [1.0, 2.0, 3.0])
    pid.reset()
    assert pid.update(0.5, DT) == pytest.approx(0.5 + 0.5 * DT)


def test_similitude_scaling_of_gains():
    g = PidGains(kp=2e4, ki=2e4, kd=300.0, threshold=0.5, output_max=3000.0)
    s = g.scaled(gain=1.69e-4, time=math.sqrt(0.1))
    assert s.kp == pytest.approx(2e4 * 1.69e-4)
    assert s.ki == pytest.approx(2e4 * 1.69e-4 / math.sqrt(0.1))
    assert s.kd == pytest.approx(300.0 * 1.69e-4 * math.sqrt(0.1))
    assert s.threshold == 0.5 and s.output_max == pytest.approx(3000.0 * 1.69e-4)


@pytest.mark.parametrize("bad", [dict(kp=-1.0), dict(ki=math.nan), dict(output_min=5.0, output_max=1.0),
                                 dict(kp=0.0, kd=1.0), dict(derivative_filter_n=0.0)])
def test_bad_gains_rejected(bad):
    fields = dict(kp=1.0, ki=1.0, kd=0.1) | bad
    with pytest.raises(ValueError):
        PidGains(**fields)


def test_bad_dt_rejected():
    with pytest.raises(ValueError, match="dt_s"):
        Pid(PidGains(kp=1.0, ki=0.0, kd=0.0)).update(1.0, 0.0)
