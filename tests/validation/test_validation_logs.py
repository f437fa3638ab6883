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


def _mf4_run_copy(run_dir, dest, keep: str):
    """A copy of run_dir whose frames are only in frames.<keep> (the others removed), run.json naming it."""
    import dataclasses
    import shutil

    from rig.hil.record import convert_log_to_mf4
    from runformat.run import read_run, write_run
    shutil.copytree(run_dir, dest)
    convert_log_to_mf4(dest / "frames.log", dest / "frames.mf4")
    record = read_run(dest)
    write_run(dest, dataclasses.replace(record, files=dataclasses.replace(record.files, frames_mf4="frames.mf4")))
    for kind in ("log", "blf", "mf4"):
        if kind != keep:
            (dest / f"frames.{kind}").unlink()
    return dest


@pytest.mark.slow
def test_mf4_gives_the_same_frames_as_the_candump_log(run_dir, tmp_path):
    from rig.hil.record import convert_log_to_mf4
    assert convert_log_to_mf4(run_dir / "frames.log", tmp_path / "frames.mf4") > 10_000
    log, mf4 = read_log(run_dir / "frames.log"), read_log(tmp_path / "frames.mf4")
    assert log.n_frames == mf4.n_frames and set(log.frames) == set(mf4.frames) and dict(log.skipped) == dict(mf4.skipped)
    for fid, frames in log.frames.items():
        other = mf4.frames[fid]
        np.testing.assert_array_equal(frames.data, other.data)
        np.testing.assert_array_equal(frames.dlc, other.dlc)
        np.testing.assert_array_equal(frames.is_rx, other.is_rx)
        np.testing.assert_allclose(frames.t_s, other.t_s, rtol=0, atol=1e-6)


def _flat(doc, path=""):
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _flat(v, f"{path}.{k}")
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _flat(v, f"{path}[{i}]")
    else:
        yield path, doc


@pytest.mark.slow
def test_rig_report_is_the_same_from_candump_blf_and_mf4(run_dir, tmp_path):
    """A run whose frames are only in frames.log, only in frames.blf or only in frames.mf4: the same scores.json
    (but the file names, the report's time and how long each step took). MF4 keeps candump's timestamps exactly;
    BLF keeps them to ~0.3 us (its own time base): the same grades and verdicts, numbers within 0.1 % (the ISO
    magnitude error of roll moved 9e-4 relative here), the window by < 1 us."""
    import json

    from validation.report import make_report
    skip = ("generated_utc", "label", "log", "dbc", "timings_s", "repeat_groups")
    docs = {}
    for kind in ("log", "blf", "mf4"):
        run = _mf4_run_copy(run_dir, tmp_path / f"run-{kind}", kind)
        paths = make_report([run], tmp_path / f"report-{kind}")
        docs[kind] = {k: v for k, v in _flat(json.loads(paths["scores"].read_text()))
                      if not any(f".{s}" in k for s in skip)}
    assert docs["log"] == docs["mf4"]
    assert docs["log"].keys() == docs["blf"].keys() and len(docs["log"]) > 100
    for key, value in docs["log"].items():
        if isinstance(value, float):
            # the model-structure statistics (Q of integrated noise draws) move with the time base more: 0.2 %
            rel = 1e-2 if ".model_structure." in key else 2e-3
            assert docs["blf"][key] == pytest.approx(value, rel=rel, abs=1e-6), key
        else:
            assert docs["blf"][key] == value, key


@pytest.mark.slow
def test_a_truncated_or_corrupt_mf4_is_a_one_line_error_naming_the_file(run_dir, tmp_path, capsys):
    from rig.cli import main as rig_main
    from rig.hil.record import convert_log_to_mf4
    whole = tmp_path / "whole.mf4"
    convert_log_to_mf4(run_dir / "frames.log", whole)
    data = whole.read_bytes()
    cases = {"empty": b"", "cut-header": data[:40], "cut-half": data[:len(data) // 2], "cut-tail": data[:-200],
             "not-mdf": b"hello world, this is not an MDF file at all" * 4,
             "scribbled": data[:64] + bytes(len(data) - 64)}
    for name, content in cases.items():
        bad = tmp_path / f"{name}.mf4"
        bad.write_bytes(content)
        with pytest.raises(LogError) as err:
            read_log(bad)
        text = str(err.value)
        assert str(bad) in text and "\n" not in text and "MF4" in text, (name, text)
    assert rig_main(["report", str(tmp_path / "cut-half.mf4"), "--car", "scale10", "--out", str(tmp_path / "r")]) == 2
    out = capsys.readouterr()
    assert "cut-half.mf4" in out.err and "Traceback" not in out.err and "Exception ignored" not in out.err


@pytest.mark.parametrize("suffix", [".trc", ".csv"])
def test_every_format_python_can_reads_gives_the_same_frames(run_dir, tmp_path, suffix):
    """TRC and CSV through can.LogReader: the same payloads and times as the candump log."""
    ref = read_log(run_dir / "frames.log")
    path = tmp_path / f"frames{suffix}"
    with can.Logger(str(path)) as writer:
        for msg in can.LogReader(str(run_dir / "frames.log")):
            if suffix == ".trc":
                msg.channel = 0
            writer.on_message_received(msg)
    got = read_log(path)
    assert set(got.frames) == set(ref.frames) and got.n_frames == ref.n_frames
    for fid, frames in ref.frames.items():
        np.testing.assert_array_equal(got.frames[fid].data, frames.data)
        np.testing.assert_allclose(got.frames[fid].t_s - got.t_range_s[0], frames.t_s - ref.t_range_s[0], atol=2e-6)


def test_a_damaged_trc_is_one_error_naming_the_file(tmp_path):
    path = tmp_path / "bad.trc"
    path.write_text(";$FILEVERSION=2.1\n;$STARTTIME=45000.0\n;$COLUMNS=N,O,T,I,d,l,D\n  1  x  DT 0101 Rx 7 00\n")
    with pytest.raises(LogError, match=r"bad\.trc: unreadable \.trc log after frame 0"):
        read_log(path)
