"""validation.logs: python-can logs into per-ID arrays, with clear errors and a tolerated cut last line."""
import can
import numpy as np
import pytest

from runlog_factory import make_run
from validation.logs import LogError, read_log


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("run"), seed=3, blf=True)


def test_log_blf_and_asc_give_the_same_frames(run_dir, tmp_path):
    log = read_log(run_dir / "frames.log")
    blf = read_log(run_dir / "frames.blf")
    asc_path = tmp_path / "frames.asc"
    with can.ASCWriter(str(asc_path)) as writer:
        for msg in can.LogReader(str(run_dir / "frames.log")):
            writer.on_message_received(msg)
    asc = read_log(asc_path)
    assert log.n_frames == blf.n_frames == asc.n_frames > 10_000
    assert set(log.frames) == set(blf.frames) == set(asc.frames) == {16 * k for k in (2, 3, 4)} | {
        0x100, 0x101, 0x110, 0x120, 0x200}
    for fid, frames in log.frames.items():
        np.testing.assert_array_equal(frames.data, blf.frames[fid].data)
        np.testing.assert_array_equal(frames.data, asc.frames[fid].data)
        np.testing.assert_allclose(frames.t_s, blf.frames[fid].t_s, atol=2e-6)
        assert frames.data.shape == (len(frames), 8) and frames.data.dtype == np.uint8
    assert not log.frames[0x20].is_rx.any() and log.frames[0x100].is_rx.all()  # BRAKE_CMD sent, IMU received


def test_a_cut_last_line_is_counted_and_the_rest_read(tmp_path):
    run = make_run(tmp_path / "crashed", seed=4, cut_last_line=True)
    whole = sum(1 for line in (run / "frames.log").read_text().splitlines(keepends=True) if line.endswith("\n"))
    log = read_log(run / "frames.log")
    assert log.skipped["truncated_lines"] == 1
    assert log.n_frames == whole


def test_a_bad_line_in_the_middle_names_file_and_line(run_dir, tmp_path):
    lines = (run_dir / "frames.log").read_text().splitlines(keepends=True)
    lines[41] = "(1700000000.041000) vcan0 10Z#00FF R\n"
    bad = tmp_path / "bad.log"
    bad.write_text("".join(lines))
    with pytest.raises(LogError, match=r"bad\.log: line 42: cannot parse"):
        read_log(bad)


def test_a_truncated_blf_is_an_error(run_dir, tmp_path):
    data = (run_dir / "frames.blf").read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogError, match=r"cut\.blf: truncated BLF file"):
        read_log(cut)


def test_unsupported_or_missing_files(tmp_path):
    with pytest.raises(LogError, match="unsupported log format '.txt'"):
        read_log(tmp_path / "x.txt")
    with pytest.raises(LogError, match="does not exist"):
        read_log(tmp_path / "missing.log")
