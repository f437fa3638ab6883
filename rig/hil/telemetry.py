"""Measured and controller signals to Rerun, in column batches: always to run.rrd, optionally to a viewer.

One `rr.log` per sample costs 30-55 us here (a 1 kHz loop with 20 signals would spend most of a core);
`send_columns` of a ~100-row batch costs ~50 us per entity whatever the rows. Even batched, ~1 ms per
100 ms batch inside the loop's interpreter cost it its period (GIL), so `Telemetry` runs in the record
writer process (rig.hil.record.BatchWriter), which hands it each trace batch. Sinks: a FileSink always;
`connect` streams to a running viewer (GrpcSink URL), `serve_port` hosts a gRPC server bound to 127.0.0.1
(never 0.0.0.0) that a viewer can connect to.

The model's twin (rig.hil.twin) goes to the same recording on the same "time" timeline: /twin/<channel> next
to the rig's estimate of it, and a top-down path (/path/measured dead-reckoned from the speed estimate and
yaw rate, /path/twin the model's x, y). The default blueprint (`blueprint`) has a tab "measured vs twin":
roll, roll rate, yaw rate, lateral acceleration, LTR, brake torques (commanded vs the twin's delivered),
speed, and the path; and a tab "rig" with the raw signals, commands and timing.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

import rerun as rr
import rerun.blueprint as rrb

from runformat.trace_schema import WHEELS as W

# entity -> (trace columns, series names); one plot per entity, SI units in the path.
ENTITIES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "measured/imu/accel_mps2": (("accel_x_mps2", "accel_y_mps2", "accel_z_mps2"), ("x", "y", "z")),
    "measured/imu/gyro_radps": (("gyro_x_radps", "gyro_y_radps", "gyro_z_radps"), ("x", "y", "z")),
    "measured/wheel_speed_radps": (tuple(f"wheel_speed_{w}_radps" for w in W), W),
    "measured/steer_rad": (("steer_meas_rad", "steer_cmd_rad"), ("measured", "command")),
    "estimate/roll_rad": (("roll_est_rad",), ("roll",)),
    "estimate/roll_rate_radps": (("roll_rate_est_radps",), ("roll rate",)),
    "estimate/ltr": (("ltr_est",), ("LTR",)),
    "estimate/yaw_rate_radps": (("yaw_rate_est_radps",), ("yaw rate",)),
    "estimate/ay_mps2": (("ay_est_mps2",), ("a_y",)),
    "estimate/speed_mps": (("speed_est_mps", "speed_target_mps"), ("estimate", "target")),
    "command/brake_request_Nm": (("brake_request_Nm",), ("request (+ right)",)),
    "command/brake_torque_Nm": (tuple(f"brake_torque_cmd_{w}_Nm" for w in W), W),
    "command/brake_duty": (tuple(f"brake_duty_{w}" for w in W), W),
    "command/throttle": (("throttle_cmd",), ("throttle",)),
    "timing/wake_lateness_s": (("wake_lateness_s",), ("wake lateness",)),
    "timing/compute_s": (("compute_s",), ("compute",)),
    "timing/sensor_to_brake_s": (("sensor_to_brake_s",), ("sensor -> brake",)),
}


# twin entity -> (sim.SIGNALS or "ltr_est", series names): the model's side of each comparison
TWIN_ENTITIES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "twin/roll_rad": (("roll_rad",), ("twin roll",)),
    "twin/roll_rate_radps": (("roll_rate_radps",), ("twin roll rate",)),
    "twin/yaw_rate_radps": (("yaw_rate_radps",), ("twin yaw rate",)),
    "twin/ay_mps2": (("ay_mps2",), ("twin a_y",)),
    "twin/ltr": (("ltr_est", "ltr"), ("twin LTR (estimator)", "twin LTR (tire loads)")),
    "twin/brake_torque_Nm": (tuple(f"brake_torque_{w}_Nm" for w in W), tuple(f"twin {w}" for w in W)),
    "twin/speed_mps": (("speed_mps",), ("twin",)),
}
# (view title, measured entities, twin entity)
COMPARISONS = (
    ("roll (rad)", ("estimate/roll_rad",), "twin/roll_rad"),
    ("roll rate (rad/s)", ("estimate/roll_rate_radps",), "twin/roll_rate_radps"),
    ("yaw rate (rad/s)", ("estimate/yaw_rate_radps",), "twin/yaw_rate_radps"),
    ("lateral acceleration (m/s^2)", ("estimate/ay_mps2",), "twin/ay_mps2"),
    ("LTR", ("estimate/ltr",), "twin/ltr"),
    ("brake torque (N m): commanded vs twin delivered", ("command/brake_torque_Nm",), "twin/brake_torque_Nm"),
    ("speed (m/s)", ("estimate/speed_mps",), "twin/speed_mps"),
)
TWIN_COLOR = (255, 140, 0)
PATH_EVERY_S = 0.02  # path points every 20 ms


def blueprint() -> rrb.Blueprint:
    """Measured vs twin per channel and the top-down path; the rig's raw signals in a second tab."""
    compare = [rrb.TimeSeriesView(origin="/", contents=[f"/{e}" for e in (*meas, twin)], name=title)
               for title, meas, twin in COMPARISONS]
    compare.append(rrb.Spatial2DView(origin="/path", name="path (m, top-down)"))
    rig = [rrb.TimeSeriesView(origin=f"/{root}", name=root) for root in ("measured", "command", "timing")]
    return rrb.Blueprint(rrb.Tabs(rrb.Grid(*compare, name="measured vs twin"), rrb.Grid(*rig, name="rig")),
                         collapse_panels=True)


class _Path:
    """A growing top-down path, logged whole (decimated) at each batch."""

    def __init__(self, entity: str, color):
        self.entity, self.color = entity, color
        self.points: list[np.ndarray] = []
        self.next_t = -np.inf

    def add(self, t_s: np.ndarray, x: np.ndarray, y: np.ndarray) -> bool:
        keep = []
        for i, t in enumerate(t_s):
            if t >= self.next_t:
                keep.append(i)
                self.next_t = t + PATH_EVERY_S
        if keep:
            self.points.append(np.column_stack([x[keep], y[keep]]))
        return bool(keep)

    def strip(self) -> np.ndarray:
        return np.concatenate(self.points)


class Telemetry:
    """One Rerun recording per run."""

    def __init__(self, rrd_path: str | Path, recording_id: str, epoch0_s: float, *, connect: str | None = None,
                 serve_port: int | None = None, static_text: dict[str, str] | None = None):
        self.epoch0_s = epoch0_s
        self.rec = rr.RecordingStream(application_id="rollover-rig", recording_id=recording_id)
        sinks: list = [rr.FileSink(str(rrd_path))]
        if connect:
            sinks.append(rr.GrpcSink(connect))
        self.serve_uri = None
        if serve_port is not None:
            server = rr.GrpcServerSink("127.0.0.1", serve_port, server_memory_limit="256MiB")
            sinks.append(server)
            self.serve_uri = server.uri
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self.rows_sent = 0
        self.twin_rows_sent = 0
        for entity, (_, names) in ENTITIES.items():
            self.rec.log(entity, rr.SeriesLines(names=list(names)), static=True)
        for entity, (_, names) in TWIN_ENTITIES.items():
            self.rec.log(entity, rr.SeriesLines(names=list(names), colors=[TWIN_COLOR] * len(names)), static=True)
        self._dead_reckoning = np.zeros(3)  # x, y, heading of the measured path since t = 0
        self._last_t = None
        self._paths = {"measured": _Path("path/measured", (40, 120, 255)), "twin": _Path("path/twin", TWIN_COLOR)}
        for entity, text in (static_text or {}).items():
            self.rec.log(entity, rr.TextDocument(text, media_type="text/markdown"), static=True)

    def send_now(self, batch: Mapping[str, np.ndarray]) -> None:
        """Send one trace batch: one send_columns per entity, indexed by epoch time and tick."""
        if len(batch["tick"]) == 0:
            return
        indexes = [rr.TimeColumn("time", timestamp=self.epoch0_s + batch["t_mono_s"]),
                   rr.TimeColumn("tick", sequence=batch["tick"])]
        for entity, (cols, _) in ENTITIES.items():
            values = np.column_stack([batch[c] for c in cols]) if len(cols) > 1 else batch[cols[0]]
            self.rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=values))
        self.rows_sent += len(batch["tick"])
        self._measured_path(batch)

    def _measured_path(self, batch: Mapping[str, np.ndarray]) -> None:
        """Dead-reckon the measured path from the speed estimate and yaw rate (Euler, tick by tick)."""
        t = batch["t_s"]
        sel = np.isfinite(t) & np.isfinite(batch["speed_est_mps"]) & np.isfinite(batch["yaw_rate_est_radps"])
        if not sel.any():
            return
        t, u, r = t[sel], batch["speed_est_mps"][sel], batch["yaw_rate_est_radps"][sel]
        dt = np.diff(np.concatenate([[t[0] if self._last_t is None else self._last_t], t]))
        x0, y0, psi0 = self._dead_reckoning
        psi = psi0 + np.cumsum(r * dt)
        x = x0 + np.cumsum(u * np.cos(psi) * dt)
        y = y0 + np.cumsum(u * np.sin(psi) * dt)
        self._dead_reckoning[:] = (x[-1], y[-1], psi[-1])
        self._last_t = float(t[-1])
        self._log_path("measured", t, x, y, self.epoch0_s + batch["t_mono_s"][sel][-1])

    def _log_path(self, which: str, t_s, x, y, epoch_s: float) -> None:
        path = self._paths[which]
        if path.add(t_s, x, y):
            self.rec.set_time("time", timestamp=float(epoch_s))
            self.rec.log(path.entity, rr.LineStrips2D([path.strip()], colors=[path.color]))

    def send_twin(self, step) -> None:
        """Send one rig.hil.twin.TwinStep: one send_columns per twin entity on the "time" timeline, and its path."""
        if len(step) == 0:
            return
        indexes = [rr.TimeColumn("time", timestamp=self.epoch0_s + step.t_mono_s)]
        for entity, (names, _) in TWIN_ENTITIES.items():
            cols = [step.ltr_est if n == "ltr_est" else step.result[n] for n in names]
            values = np.column_stack(cols) if len(cols) > 1 else cols[0]
            self.rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=values))
        self.twin_rows_sent += len(step)
        self._log_path("twin", step.t_s, step.result["x_m"], step.result["y_m"], self.epoch0_s + step.t_mono_s[-1])

    def close(self) -> None:
        """Flush everything to the sinks and end the recording (writes the .rrd footer)."""
        try:
            self.rec.flush(timeout_sec=10.0)
        finally:
            self.rec.disconnect()
