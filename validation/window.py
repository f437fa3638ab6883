"""Which part of a log is the maneuver: t = 0 and the scored window, and how they were found.

A run directory's run.json gives t = 0 (t0_epoch_s, the tick the rig started the maneuver); the rig's
own log ends when the car confirmed DISARM, so the window runs from t = 0 to the log's end. A bare
log (python-can's Logger or candump started before the rig's session and stopped after it) holds
the car's frames before the session and after DISARM too; scored to its last frame, the seconds
after DISARM (the car coasting or braking fail-safe, commands stopped) are compared with a model
that is still being driven. The window is then found from the log itself, in this order:

1. the rig's session frames: RIG_HEARTBEAT rig_state RUNNING, which the rig sends from the tick it
   starts the maneuver (its t = 0) until it stops, ended early by a DISARM or ESTOP RIG_COMMAND;
2. the car's own ARM to DISARM: CAR_STATUS state ARMED, its first block that holds the first steer,
   the window starting LEAD_S before that steer (an approach at speed before it is not the maneuver);
3. the steering alone: from LEAD_S before the first steer to the log's end.

`--window T0:T1` (seconds from the log's first frame) overrides all of them; t = 0 is then the
first frame. The window's source is part of every report.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_proto.codec import CarState, RigCommand, RigState

from .decode import DecodedLog
from .measured import MeasurementError, steer_onset_s

LEAD_S = 0.3  # the straight before the first steer a window found from the steering keeps (bias estimate)


@dataclass(frozen=True)
class ManeuverWindow:
    """t = 0 in log time, the window relative to it (None: the frames' own start or end), and its source."""

    t0_epoch_s: float
    start_s: float | None
    end_s: float | None
    source: str
    log_start_s: float  # the log's first frame, in log time

    def relative_to_log(self) -> tuple[float | None, float | None]:
        """The window in seconds from the log's first frame."""
        shift = self.t0_epoch_s - self.log_start_s
        return (None if self.start_s is None else self.start_s + shift,
                None if self.end_s is None else self.end_s + shift)


def parse_window(text: str, what: str = "--window") -> tuple[float, float]:
    """'T0:T1' in seconds (T1 > T0 >= 0) -> (T0, T1); anything else is a MeasurementError naming it."""
    head, sep, tail = str(text).partition(":")
    try:
        t0, t1 = float(head), float(tail)
    except ValueError:
        t0 = t1 = float("nan")
    if not sep or not (np.isfinite(t0) and np.isfinite(t1) and 0 <= t0 < t1):
        raise MeasurementError(f"{what} {text!r}: expected T0:T1, seconds from the log's first frame with "
                               f"0 <= T0 < T1 (e.g. 2.5:6.5)")
    return t0, t1


def _first_block(mask: np.ndarray, containing: int | None = None) -> tuple[int, int] | None:
    """(first, last) index of the first run of True in mask (the one holding `containing`, when given)."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return None
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.r_[idx[0], idx[breaks + 1]]
    ends = np.r_[idx[breaks], idx[-1]]
    k = 0
    if containing is not None:
        k = int(np.searchsorted(ends, containing))
        if k >= starts.size or starts[k] > containing:
            return None
    return int(starts[k]), int(ends[k])


def _stop_command_after(decoded: DecodedLog, t_epoch: float) -> float | None:
    """The first DISARM or ESTOP RIG_COMMAND after t_epoch."""
    if "RIG_COMMAND" not in decoded:
        return None
    cmd = decoded["RIG_COMMAND"]
    stop = np.isin(cmd["command"], (int(RigCommand.DISARM), int(RigCommand.ESTOP))) & (cmd.t_s > t_epoch)
    return float(cmd.t_s[stop][0]) if stop.any() else None


def _steer_onset_epoch(decoded: DecodedLog) -> float:
    if "STEER_MEAS" not in decoded or decoded["STEER_MEAS"].t_s.size < 3:
        raise MeasurementError(f"{decoded.log.path}: no valid STEER_MEAS frames to find the maneuver in")
    steer = decoded["STEER_MEAS"]
    return steer_onset_s(steer.t_s, steer["steer_angle_rad"])


def find_window(decoded: DecodedLog, log_window_s: tuple[float, float] | None = None) -> ManeuverWindow:
    """The maneuver's window of a log without run.json (see the module docstring)."""
    log_start = float(decoded.log.t_range_s[0])
    if log_window_s is not None:
        return ManeuverWindow(log_start, float(log_window_s[0]), float(log_window_s[1]),
                              "given (--window), seconds from the log's first frame", log_start)
    if "RIG_HEARTBEAT" in decoded:
        hb = decoded["RIG_HEARTBEAT"]
        block = _first_block(hb["rig_state"] == int(RigState.RUNNING))
        if block is not None:
            i0, i1 = block
            t0 = float(hb.t_s[i0])
            ends = [float(hb.t_s[i1 + 1]) if i1 + 1 < hb.t_s.size else None, _stop_command_after(decoded, t0)]
            ends = [e for e in ends if e is not None]
            end = min(ends) - t0 if ends else None
            how = ("the rig's session frames: RIG_HEARTBEAT rig_state RUNNING from the maneuver's start"
                   + (" to the rig's stop (DISARM or heartbeat leaving RUNNING)" if ends else " to the log's end"))
            return ManeuverWindow(t0, 0.0, end, how, log_start)
    onset = _steer_onset_epoch(decoded)
    if "CAR_STATUS" in decoded:
        st = decoded["CAR_STATUS"]
        at = int(np.searchsorted(st.t_s, onset))
        block = _first_block(st["state"] == int(CarState.ARMED), containing=min(at, st.t_s.size - 1))
        if block is not None:
            i0, i1 = block
            armed = float(st.t_s[i0])
            start = max(armed, onset - LEAD_S)
            ends = [float(st.t_s[i1 + 1]) if i1 + 1 < st.t_s.size else None, _stop_command_after(decoded, armed)]
            ends = [e for e in ends if e is not None]
            end = min(ends) - start if ends else None
            return ManeuverWindow(start, 0.0, end, f"the car's ARM to DISARM (CAR_STATUS state ARMED), from "
                                  f"{start - armed:.3f} s after ARM ({LEAD_S:g} s before the first steer at most)"
                                  + (" to DISARM" if ends else " to the log's end"), log_start)
    start = max(log_start, onset - LEAD_S)
    return ManeuverWindow(start, 0.0, None, f"the steering: from {LEAD_S:g} s before the first steer to the "
                          f"log's end (no session or ARM frames in the log)", log_start)
