"""Measured and controller signals to Rerun, in column batches: always to run.rrd, optionally to a viewer.

One `rr.log` per sample costs 30-55 us here (a 1 kHz loop with 20 signals would spend most of a core);
`send_columns` of a ~100-row batch costs ~50 us per entity whatever the rows. Even batched, ~1 ms per
100 ms batch inside the loop's interpreter cost it its period (GIL), so `Telemetry` runs in the record
writer process (rig.record.BatchWriter), which hands it each trace batch. Sinks: a FileSink always; `connect` streams to a running viewer (GrpcSink URL),
`serve_port` hosts a gRPC server bound to 127.0.0.1 (never 0.0.0.0) that a viewer can connect to.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

import rerun as rr

from rig.trace_schema import WHEELS as W

# entity -> (trace columns, series names); one plot per entity, SI units in the path.
ENTITIES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "measured/imu/accel_mps2": (("accel_x_mps2", "accel_y_mps2", "accel_z_mps2"), ("x", "y", "z")),
    "measured/imu/gyro_radps": (("gyro_x_radps", "gyro_y_radps", "gyro_z_radps"), ("x", "y", "z")),
    "measured/wheel_speed_radps": (tuple(f"wheel_speed_{w}_radps" for w in W), W),
    "measured/steer_rad": (("steer_meas_rad", "steer_cmd_rad"), ("measured", "command")),
    "estimate/roll_rad": (("roll_est_rad",), ("roll",)),
    "estimate/roll_rate_radps": (("roll_rate_est_radps",), ("roll rate",)),
    "estimate/ltr": (("ltr_est",), ("LTR",)),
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
        self.rec.set_sinks(*sinks)
        self.rows_sent = 0
        for entity, (_, names) in ENTITIES.items():
            self.rec.log(entity, rr.SeriesLines(names=list(names)), static=True)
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

    def close(self) -> None:
        """Flush everything to the sinks and end the recording (writes the .rrd footer)."""
        try:
            self.rec.flush(timeout_sec=10.0)
        finally:
            self.rec.disconnect()
