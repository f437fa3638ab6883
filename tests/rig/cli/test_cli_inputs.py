"""Every bad input to the `rig` command line gets a clear answer, one table row per case.

Each row of BAD runs `rig ...` (rig.cli.main, in this process) in a fresh directory and must end with exit
status 2, exactly one line on stderr that names what was wrong (the option or file, the value) and says
what was expected, no traceback, nothing written outside the output directory, and an answer within
ROW_TIMEOUT_S. The rows that used to hang, and Ctrl-C early in a command, run `rig` as a subprocess
with a hard timeout. Placeholders in a row's argv: {file} a plain file (so {file}/sub cannot be a
directory), {latin1} a TOML file that is not UTF-8, {long}/{longpath} a
name/path longer than the file system allows, {cfg:NAME} a TOML written from CONFIGS[NAME],
{run} a valid run directory, {plan} a valid campaign plan, {fifo} a FIFO
(fifo.toml; {fifolog} frames.log) that nobody writes, {runjson:NAME} a run directory whose run.json is RUN_JSONS[NAME].
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from rig.cli import EXIT_INPUT, build_parser, main
from runlog_factory import make_run
from repo_paths import REPO

PLAN = REPO / "campaigns" / "seed-study.toml"  # a valid campaign plan
ROW_TIMEOUT_S = 60.0  # in-process rows answer in well under a second; the margin is for a loaded machine
HANG_TIMEOUT_S = 90.0  # subprocess rows: start-up (numpy, numba, scipy) on a busy 2-core machine

CONFIGS = {
    "bus3": "bus = 3\n",
    "bus_list": "bus = [1, 2]\n",
    "loop_str": "loop = 'fast'\n",
    "car_lost_inf": "[loop]\ncar_lost_s = inf\n",
    "shutdown_inf": "[loop]\nshutdown_s = inf\n",
    "batch_huge": "[loop]\nbatch_s = 1e9\n",
    "stale_huge": "[loop]\nstale_ticks = 100000000000000000\n",
    "stale_float": "[loop]\nstale_ticks = 1e17\n",
    "rate_tiny": "[loop]\nrate_hz = 1e-9\n",
    "rate_nan": "[loop]\nrate_hz = nan\n",
    "rate_scale_0": "[loop]\nrate_scale = 0\n",
    "max_rx_0": "[loop]\nmax_rx_per_tick = 0\n",
    "arm_inf": "[session]\narm_timeout_s = inf\n",
    "connect_0": "[session]\nconnect_timeout_s = 0\n",
    "approach_huge": "[session]\napproach_timeout_s = 1e300\n",
    "unknown_table": "[loops]\nrate_hz = 100\n",
    "bus_interface_int": "[bus]\ninterface = 3\n",
    "bus_filters_ints": "[bus]\nfilters = [1]\n",
    "bus_filter_str": "[bus]\nfilters = [[1, 'a']]\n",
    "bus_options_int": "[bus]\noptions = 3\n",
    "bus_bitrate_huge": "[bus]\nbitrate = 100000000\n",
    "bus_bitrate_float": "[bus]\nbitrate = 1e6\n",
    "bus_unknown_key": "[bus]\nchanel = 'vcan0'\n",
    "not_toml": "[loop\n",
}

RUN_JSONS = {  # name -> the text of run.json
    "list": "[]",
    "string": '"run"',
    "null": "null",
    "number": "3",
    "files_int": {"files": 3},
    "files_list": {"files": ["frames.log"]},
    "frames_log_int": {"files": {"frames_log": 5}},
    "frames_log_escape": {"files": {"frames_log": "../../../../etc/passwd"}},
    "dbc_str": {"dbc": "car.dbc"},
    "dbc_file_int": {"dbc": {"file": 7}},
    "config_list": {"config": []},
    "maneuver_int": {"config": {"maneuver": 5}},
    "maneuver_list": {"config": {"maneuver": [1, 2]}},
    "maneuver_bad_key": {"config": {"maneuver": {"bogus": 1}}},
    "car_str": {"car": "scale10"},
    "t0_str": {"t0_epoch_s": "noon"},
    "car_step_huge": lambda doc: doc["car"]["params"]["integration"].update(max_step_s=1e9),
    "car_mass_nan": lambda doc: doc["car"]["params"]["mass"].update(total_kg="nan"),
}


def _row(cmd: str, *argv: str, says: tuple[str, ...] = ()):
    return pytest.param([cmd, *argv], says, id=f"{cmd} {' '.join(argv)}"[:90])


EMU = ("--bus", "virtual:cli-inputs")
BAD = [
    # --- output paths that cannot be written (a path under a plain file) ---
    _row("sim", "--out", "{file}/sub", says=("--out", "sub")),
    _row("sil", "--out", "{file}/sub", says=("--out",)),
    _row("sil", "--compare", "--out", "{file}/sub", says=("--out",)),
    _row("tune", "--out", "{file}/x.toml", says=("--out",)),
    _row("identify", "{run}", "--out", "{file}/x.toml", says=("--out",)),
    _row("report", "{run}", "--out", "{file}/sub", says=("--out",)),
    _row("run", "--runs-dir", "{file}/sub", says=("--runs-dir",)),
    _row("demo", "--runs-dir", "{file}/sub", says=("--runs-dir",)),
    # a name longer than the file system allows (ENAMETOOLONG from the first stat: was a traceback, exit 1)
    _row("sim", "--out", "{long}", says=("--out", "File name too long")),
    _row("sim", "--out", "{longpath}", says=("--out", "File name too long")),
    _row("sil", "--out", "{long}", says=("--out",)),
    _row("tune", "--out", "{long}/x.toml", says=("--out",)),
    _row("identify", "{run}", "--out", "{long}.toml", says=("--out",)),
    _row("report", "{run}", "--out", "{long}", says=("--out",)),
    _row("run", "--runs-dir", "{long}", says=("--runs-dir",)),
    _row("report", "{long}", says=("RUN", "File name too long")),
    _row("campaign", "{plan}", "--out", "{file}/sub", says=("--out", "sub")),  # was NotADirectoryError, exit 1
    _row("campaign", "{plan}", "--out", "{long}", says=("--out", "File name too long")),
    # --- an empty output path (`--out "$DIR"` with DIR unset) wrote into the current directory, exit 0 ---
    *[_row(*argv, says=(option, "expected a path")) for *argv, option in (
        ("sim", "--out", "", "--out"), ("sil", "--out", " ", "--out"), ("tune", "--out", "", "--out"),
        ("identify", "{run}", "--out", "", "--out"), ("report", "{run}", "--out", "", "--out"),
        ("run", "--runs-dir", "", "--runs-dir"), ("demo", "--runs-dir", "", "--runs-dir"),
        ("campaign", "{plan}", "--out", "", "--out"))],
    # --- a FIFO where a file is read: opening it blocked the command for good (a hang) ---
    *[_row(*argv, says=(option, "FIFO")) for *argv, option in (
        ("sim", "--car", "{fifo}", "--car"), ("tune", "--car", "{fifo}", "--car"),
        ("tune", "--config", "{fifo}", "--config"), ("sil", "--config", "{fifo}", "--config"),
        ("sil", "--monte-carlo", "3", "--uncertainty", "{fifo}", "--uncertainty"),
        ("emulate", *EMU, "--config", "{fifo}", "--config"), ("emulate", *EMU, "--car", "{fifo}", "--car"),
        ("run", "--config", "{fifo}", "--config"), ("run", "--controller-config", "{fifo}", "--controller-config"),
        ("run", "--emulate-car", "{fifo}", "--emulate-car"), ("demo", "--config", "{fifo}", "--config"),
        ("demo", "--emulate-car", "{fifo}", "--emulate-car"), ("report", "{run}", "--config", "{fifo}", "--config"),
        ("report", "{run}", "--dbc", "{fifo}", "--dbc"), ("report", "{fifolog}", "--car", "scale10", "RUN"),
        ("identify", "{run}", "--dbc", "{fifo}", "--dbc"), ("campaign", "{fifo}", "PLAN.toml"),
        ("campaign", "{plan}", "--emulate-car", "{fifo}", "--emulate-car"))],
    _row("identify", "{longpath}", says=("RUN", "File name too long")),
    # --- files that are not UTF-8 ---
    _row("run", "--config", "{latin1}", says=("latin1.toml", "UTF-8")),
    _row("run", "--controller-config", "{latin1}", says=("latin1.toml", "UTF-8")),
    _row("sil", "--config", "{latin1}", says=("latin1.toml", "UTF-8")),
    _row("tune", "--config", "{latin1}", says=("latin1.toml", "UTF-8")),
    _row("sim", "--car", "{latin1}", says=("latin1.toml", "UTF-8")),
    _row("emulate", *EMU, "--config", "{latin1}", says=("latin1.toml", "UTF-8")),
    _row("report", "{run}", "--config", "{latin1}", says=("latin1.toml", "UTF-8")),
    _row("report", "{runjson:latin1}", says=("run.json", "UTF-8")),
    # --- division by zero, hangs, absurd rates ---
    _row("run", "--rate-hz", "0", says=("--rate-hz", "0")),
    _row("run", "--rate-hz", "1e-9", says=("--rate-hz", "1e-9")),
    _row("run", "--rate-hz", "inf", says=("--rate-hz", "inf")),
    _row("run", "--rate-hz", "nan", says=("--rate-hz", "nan")),
    _row("run", "--rate-hz", "lots", says=("--rate-hz", "lots")),
    _row("run", "--rate-scale", "0", says=("--rate-scale", "0")),
    _row("run", "--rate-scale", "2", says=("--rate-scale", "2")),
    _row("run", "--rate-hz", "100", "--rate-scale", "1", says=("rate_hz", "250")),
    _row("demo", "--rate-hz", "0", says=("--rate-hz",)),
    _row("sil", "--rate-hz", "0", says=("--rate-hz", "0")),
    _row("sil", "--rate-hz", "1e9", says=("--rate-hz", "1e9")),
    _row("sil", "--rate-hz", "1e-6", says=("--rate-hz", "1e-6")),
    _row("sil", "--rate-hz", "inf", says=("--rate-hz", "inf")),
    _row("emulate", *EMU, "--rate-scale", "0", says=("--rate-scale", "0")),
    _row("emulate", *EMU, "--rate-scale", "nan", says=("--rate-scale", "nan")),
    # --- integration step, speeds, seeds, sweeps ---
    _row("sim", "--dt-ms", "1e-12", says=("--dt-ms", "1e-12")),
    _row("sim", "--dt-ms", "nan", says=("--dt-ms", "nan")),
    _row("sim", "--dt-ms", "1e9", says=("--dt-ms", "1e9")),
    _row("sim", "--dt-ms", "-1", says=("--dt-ms", "-1")),
    _row("sim", "--speed-kph", "1e300", says=("--speed-kph", "1e300")),
    _row("sim", "--speed-kph", "inf", says=("--speed-kph", "inf")),
    _row("sim", "--speed-kph", "-5", says=("--speed-kph", "-5")),
    _row("sim", "--speed-kph", "0", says=("--speed-kph", "0")),
    _row("sim", "--car", "scale10", "--speed-kph", "300", "--speed-basis", "car", says=("--speed-kph", "300")),
    _row("sim", "--car", "nosuch", says=("nosuch",)),
    _row("sim", "--car", "{file}", says=("--car",)),
    _row("sim", "--car", "{car:max_step_s=1e9}", says=("--car", "max_step_s", "1000000000.0")),
    _row("sim", "--car", "{car:max_step_s=0}", says=("--car", "max_step_s")),
    _row("sil", "--car", "{car:max_step_s=1e9}", says=("--car", "max_step_s")),
    _row("sim", "--car", "{car:total_kg=inf}", says=("--car", "total_kg", "inf")),
    _row("sil", "--speed-kph", "1e300", says=("--speed-kph",)),
    _row("sil", "--seed", "-1", says=("--seed", "-1")),
    _row("sil", "--seed", "1e3", says=("--seed", "1e3")),
    _row("sil", "--seed", str(2**64), says=("--seed",)),
    _row("sil", "--processes", "0", says=("--processes", "0")),
    _row("sil", "--processes", "100000", says=("--processes", "100000")),
    _row("sil", "--sweep", "--step-kph", "1e300", says=("--step-kph", "1e300")),
    _row("sil", "--sweep", "--step-kph", "1e-300", says=("--step-kph", "1e-300")),
    _row("sil", "--sweep", "--from-kph", "nan", says=("--from-kph", "nan")),
    _row("sil", "--sweep", "--from-kph", "80", "--to-kph", "30", says=("--from-kph", "--to-kph")),
    _row("sil", "--sweep", "--resolution-kph", "0", says=("--resolution-kph", "0")),
    _row("tune", "--speed-kph", "inf", says=("--speed-kph", "inf")),
    _row("tune", "--ay-g", "nan", says=("--ay-g", "nan")),
    _row("tune", "--ay-g", "5", says=("--ay-g", "5")),
    _row("tune", "--detune", "0", says=("--detune", "0")),
    _row("run", "--speed-kph", "1e6", says=("--speed-kph", "1e6")),
    _row("run", "--speed-kph", "1e300", says=("--speed-kph", "1e300")),
    _row("run", "--speed-kph", "inf", says=("--speed-kph", "inf")),
    _row("run", "--speed-kph", "200", "--speed-basis", "car", says=("--speed-kph", "200")),
    _row("emulate", *EMU, "--speed-kph", "1e6", says=("--speed-kph", "1e6")),
    _row("emulate", *EMU, "--speed-kph", "inf", says=("--speed-kph", "inf")),
    _row("emulate", *EMU, "--speed-kph", "-1", says=("--speed-kph", "-1")),
    # --- durations ---
    _row("run", "--duration-s", "-1", says=("--duration-s", "-1")),
    _row("run", "--duration-s", "nan", says=("--duration-s", "nan")),
    _row("run", "--duration-s", "inf", says=("--duration-s", "inf")),
    _row("emulate", *EMU, "--duration-s", "-1", says=("--duration-s", "-1")),
    _row("emulate", *EMU, "--duration-s", "nan", says=("--duration-s", "nan")),
    _row("emulate", *EMU, "--duration-s", "0", says=("--duration-s", "0")),
    # --- loop timing, realtime, budget ---
    _row("run", "--spin-us", "inf", says=("--spin-us", "inf")),
    _row("run", "--spin-us", "-1", says=("--spin-us", "-1")),
    _row("run", "--phase-guard-us", "1e9", says=("--phase-guard-us", "1e9")),
    _row("run", "--rt-priority", "100", says=("--rt-priority", "100")),
    _row("run", "--cpu", "-1", says=("--cpu", "-1")),
    _row("run", "--cpu", "100000", says=("--cpu", "100000")),
    _row("run", "--cpu", "1023", says=("--cpu", "1023", "a CPU this process may run on")),  # no such CPU here
    _row("run", "--max-overrun-fraction", "2", says=("--max-overrun-fraction", "2")),
    _row("run", "--max-p99-lateness-us", "nan", says=("--max-p99-lateness-us", "nan")),
    _row("run", "--max-p99-latency-us", "-5", says=("--max-p99-latency-us", "-5")),
    # --- rerun ---
    _row("run", "--rerun-serve", "99999", says=("--rerun-serve", "99999")),
    _row("run", "--rerun-serve", "-1", says=("--rerun-serve", "-1")),
    _row("run", "--rerun-serve", "http", says=("--rerun-serve", "http")),
    _row("run", "--rerun-connect", "not a url", says=("--rerun-connect", "not a url")),
    _row("run", "--rerun-connect", "rerun+http://127.0.0.1:99999/proxy", says=("--rerun-connect",)),
    _row("run", "--rerun-connect", "ftp://127.0.0.1:9876/proxy", says=("--rerun-connect", "ftp")),
    # --- the --config file of rig run ---
    *[_row("run", "--config", f"{{cfg:{name}}}", says=(f"{name}.toml",)) for name in CONFIGS],
    # --- bus arguments ---
    _row("run", "--bus", "nosuch:x", says=("nosuch",)),
    _row("run", "--bus", "virtual", says=("--bus", "virtual")),
    _row("run", "--bitrate", "-5", says=("--bitrate", "-5")),
    _row("run", "--bitrate", "1e9", says=("--bitrate", "1e9")),
    _row("run", "--filter", "zz", says=("--filter", "zz")),
    _row("run", "--filter", "0x800:0x7ff", says=("--filter", "0x800")),
    _row("run", "--bus-kwargs", "novalue", says=("--bus-kwargs", "novalue")),
    _row("run", "--bus-kwargs", "1x=2", says=("--bus-kwargs", "1x=2")),
    _row("run", "--bus-kwargs", "channel=x", says=("--bus-kwargs", "channel")),
    _row("run", "-i", "virtual", says=("-i/--interface", "-c/--channel")),
    _row("run", "-c", "vcan0", says=("-c/--channel", "-i/--interface")),
    _row("run", "-i", "nosuch", "-c", "x", says=("--interface", "nosuch")),
    _row("run", "--bus", "virtual:x", "-c", "y", says=("--bus", "-c/--channel")),
    _row("run", "--filter", "100:7FC", "zz:1", says=("--filter", "zz:1")),
    _row("demo", "-b", "0", says=("--bitrate", "0")),
    _row("emulate", says=("--bus",)),
    _row("emulate", "--bus", "virtual:x", "--interface", "virtual", says=("--bus", "--interface")),
    _row("emulate", "--bus", "nosuch:x", says=("nosuch",)),
    _row("emulate", *EMU, "--bitrate", "0", says=("--bitrate", "0")),
    # --- run directories and their run.json ---
    *[_row("report", f"{{runjson:{name}}}", says=("run.json",)) for name in RUN_JSONS],
    *[_row("identify", f"{{runjson:{name}}}", says=("run.json",)) for name in ("list", "null", "files_int",
                                                                                 "maneuver_int", "car_str")],
    _row("report", "{file}/nosuch", says=("nosuch",)),
    _row("identify", "{run}", "--params", "bogus", says=("--params", "bogus")),
    # --- argparse's own errors, made one line ---
    _row("sim", "--maneuver", "loop", says=("--maneuver", "loop")),
    _row("sim", "--bogus", says=("--bogus",)),
]


@pytest.fixture(scope="module")
def valid_run(tmp_path_factory) -> Path:
    return make_run(tmp_path_factory.mktemp("valid") / "run")


@contextmanager
def deadline(seconds: float):
    """Fail the row if it has not answered within seconds (SIGALRM interrupts Python code in the main thread)."""
    def expired(*_):
        raise TimeoutError(f"no answer within {seconds:g} s")
    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def tree(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under root: relative path -> (size, mtime_ns)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in filenames + dirnames:
            p = Path(dirpath, name)
            st = p.lstat()
            out[str(p.relative_to(root))] = (st.st_size if p.is_file() else -1, st.st_mtime_ns)
    return out


def expand(argv: list[str], root: Path, valid_run: Path) -> list[str]:
    """The row's placeholders made real under root."""
    (root / "file").write_text("a plain file\n")
    (root / "inputs").mkdir()
    (root / "inputs" / "latin1.toml").write_bytes('name = "Fahrzeug \u00e4"\n'.encode("latin-1"))
    os.mkfifo(root / "inputs" / "fifo.toml")  # nobody writes it: a read blocks until the row's deadline
    os.mkfifo(root / "inputs" / "frames.log")
    out = []
    for arg in argv:
        if arg.startswith("{cfg:"):
            name = arg[5:-1]
            arg = str(root / "inputs" / f"{name}.toml")
            Path(arg).write_text(CONFIGS[name])
        elif arg.startswith("{car:"):  # {car:KEY=VALUE}: scale10 with one line of its TOML replaced
            import re

            import sim
            key, value = arg[5:-1].split("=")
            text = re.sub(rf"(?m)^{key} = .*$", f"{key} = {value}", sim.params_to_toml(sim.load_preset("scale10")))
            arg = str(root / "inputs" / "car.toml")
            Path(arg).write_text(text)
        elif arg.startswith("{runjson:"):
            name = arg[9:-1]
            run = root / "inputs" / "badrun"
            shutil.copytree(valid_run, run)
            if name == "latin1":
                (run / "run.json").write_bytes(b'{"schema": "rig-run/1", "car": "\xe4"}')
            else:
                doc = RUN_JSONS[name]
                base = json.loads((valid_run / "run.json").read_text())
                if isinstance(doc, dict):
                    doc = json.dumps({**base, **doc})
                elif callable(doc):  # an edit deeper in the document
                    doc(base)
                    doc = json.dumps(base)
                (run / "run.json").write_text(doc)
            arg = str(run)
        else:
            arg = arg.replace("{file}", str(root / "file")).replace("{latin1}", str(root / "inputs" / "latin1.toml"))
            arg = arg.replace("{run}", str(valid_run)).replace("{plan}", str(PLAN))
            arg = arg.replace("{fifo}", str(root / "inputs" / "fifo.toml"))
            arg = arg.replace("{fifolog}", str(root / "inputs" / "frames.log"))
            # one component of 300 bytes (NAME_MAX is 255), or 3000 short components (PATH_MAX is 4096)
            arg = arg.replace("{longpath}", str(root / ("d/" * 3000))).replace("{long}", str(root / ("a" * 300)))
        out.append(arg)
    return out


@pytest.mark.parametrize("argv, says", BAD)
def test_bad_input_gets_one_clear_line_and_exit_2(argv, says, tmp_path, valid_run, monkeypatch, capsys):
    root = tmp_path / "root"
    root.mkdir()
    argv = expand(argv, root, valid_run)
    work = root / "work"  # the current directory: default outputs (runs/, report/) would land here
    work.mkdir()
    monkeypatch.chdir(work)
    before, run_before = tree(root), tree(valid_run)
    capsys.readouterr()
    with deadline(ROW_TIMEOUT_S):
        code = main(argv)
    captured = capsys.readouterr()
    err_lines = [line for line in captured.err.splitlines() if line.strip()]
    assert code == EXIT_INPUT, (code, captured.err)
    assert "Traceback" not in captured.err + captured.out
    assert len(err_lines) == 1, captured.err
    line = err_lines[0]
    assert line.startswith(f"rig {argv[0]}: error: "), line
    for text in says:
        text = text.replace("{file}", str(root / "file"))
        assert text in line, (text, line)
    assert any(w in line for w in ("expected", "must", "unknown", "no such", "does not exist", "not ", "cannot",
                                   "invalid", "unrecognized", "required")), line
    after = tree(root)
    assert {k: v for k, v in after.items() if k not in before or before[k] != v} == {}, "wrote outside the output"
    assert tree(valid_run) == run_before


# ---- rows that once hung or died at start-up: a real `rig` process with a hard timeout ------------------------


def rig_process(args: list[str], cwd: Path, memory_limit_bytes: int | None = None) -> subprocess.Popen:
    """A real `rig` child; `memory_limit_bytes` caps its address space (RLIMIT_AS)."""
    def child_setup():
        signal.signal(signal.SIGINT, signal.SIG_DFL)  # a shell's background job ignores SIGINT, and so would the child
        if memory_limit_bytes is not None:
            import resource
            resource.setrlimit(resource.RLIMIT_AS, (memory_limit_bytes, memory_limit_bytes))
    return subprocess.Popen([sys.executable, "-m", "rig.cli", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            preexec_fn=child_setup)


def one_line_input_error(proc: subprocess.Popen, cwd: Path) -> str:
    """Wait (bounded) for the child; it must exit 2 with one line on stderr, no traceback, nothing written."""
    try:
        _, err = proc.communicate(timeout=HANG_TIMEOUT_S)
    finally:
        proc.kill()
    assert proc.returncode == EXIT_INPUT, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert list(cwd.iterdir()) == []
    return err


# slow: a child `rig` each (2-3 s), as the device and Ctrl-C rows below
@pytest.mark.slow
@pytest.mark.parametrize("args", [["run", "--rate-hz", "1e-9"], ["sil", "--rate-hz", "1e9"],
                                  ["sil", "--rate-hz", "1e-6"], ["emulate", "--bus", "virtual:h", "--duration-s", "-1"]],
                         ids=" ".join)
def test_former_hangs_answer_within_a_bounded_time(args, tmp_path):
    one_line_input_error(rig_process(args, tmp_path), tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("args, option", [(["sim", "--car", "/dev/zero"], "--car"),
                                          (["run", "--config", "/dev/zero"], "--config"),
                                          (["report", "/dev/zero"], "RUN"),
                                          (["campaign", "/dev/urandom"], "PLAN.toml")], ids=lambda v: str(v))
def test_a_device_is_refused_not_read(args, option, tmp_path):
    """/dev/zero never ends: reading it as a settings file filled the memory (MemoryError after gigabytes). The
    child runs under a 3 GiB address-space limit, so a regression fails this row instead of the machine."""
    err = one_line_input_error(rig_process(args, tmp_path, memory_limit_bytes=3 << 30), tmp_path)
    assert option in err and "device" in err, err


def wait_for_interpreter(proc: subprocess.Popen, timeout_s: float = HANG_TIMEOUT_S) -> None:
    """Until the child has loaded its first extension module from site-packages: Python's own start-up
    (its `site` import) is over. A SIGINT before that is CPython's fatal start-up error, not the rig's."""
    maps = Path(f"/proc/{proc.pid}/maps")
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and proc.poll() is None:
        try:
            if "site-packages" in maps.read_text():
                return
        except OSError:
            pass
        time.sleep(0.002)


@pytest.mark.slow
@pytest.mark.parametrize("after_s", [0.0, 0.1, 0.3, 0.6, 0.8, 1.5])
def test_ctrl_c_early_in_a_command_is_a_clean_exit(after_s, tmp_path):
    proc = rig_process(["sim", "--car", "suv", "--speed-kph", "60"], tmp_path)
    wait_for_interpreter(proc)
    time.sleep(after_s)
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=HANG_TIMEOUT_S)
    finally:
        proc.kill()
    assert "Traceback" not in err, err
    # killed by SIGINT before Python's handler exists, or rig's answer; 0 if the simulation was already done
    assert proc.returncode in (-signal.SIGINT, 130, 0), (proc.returncode, err)
    if proc.returncode == 130:
        assert err.strip() in ("rig: interrupted", "rig sim: interrupted"), err
    codes.append(proc.returncode)


codes: list[int] = []


@pytest.mark.slow  # with the rows above
def test_ctrl_c_rows_did_interrupt():
    """The rows above are no proof if every child had finished (or ignored SIGINT) before it came."""
    if len(codes) < 6:
        pytest.skip("run with the Ctrl-C rows")
    assert codes.count(130) >= 3, codes


# ---- the conventions: exit codes in --help, --version, --debug, -q, bugs keep their traceback ------------------


def test_help_states_the_exit_codes(capsys):
    for argv in (["--help"], ["run", "--help"], ["report", "--help"]):
        assert main(argv) == 0
        text = " ".join(capsys.readouterr().out.split())
        assert "1 a run that failed" in text and "2 bad input" in text, argv


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("rig ")


def test_debug_shows_the_traceback_of_an_input_error(capsys):
    assert main(["sim", "--car", "nosuch", "--debug"]) == EXIT_INPUT
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("rig sim: error: ")
    assert main(["--debug", "sim", "--car", "nosuch"]) == EXIT_INPUT
    assert "Traceback" in capsys.readouterr().err


def test_a_value_error_from_the_library_is_a_bug_with_its_traceback(valid_run, tmp_path, monkeypatch):
    """The CLI used to turn any ValueError into a user error, which hid real bugs."""
    import validation.report

    def broken(*args, **kwargs):
        raise ValueError("a bug in the report")
    monkeypatch.setattr(validation.report, "make_report", broken)
    with pytest.raises(ValueError, match="a bug in the report"):
        main(["report", str(valid_run), "--out", str(tmp_path / "out")])


def test_every_subcommand_has_the_common_options():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, p in sub.choices.items():
        options = {o for a in p._actions for o in a.option_strings}
        assert {"-v", "-q", "--debug"} <= options, name


def _path_arguments():
    """(command, option or None for a positional, its shown name) of every argument the parsers read as a path."""
    from rig.cli import options
    kinds = {options.input_file, options.preset_or_file, options.usable_path, options.out_path,
             options.maneuver_name}
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name, p in sub.choices.items():
        for a in p._actions:
            if a.type in kinds:
                yield name, (a.option_strings[0] if a.option_strings else None), a.metavar or a.dest.upper()


def test_a_nul_byte_in_any_path_argument_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    """A name no system call takes (a NUL byte) is refused by the argument's own type, for every path
    argument of every command, before any work starts, in one line naming the argument."""
    monkeypatch.chdir(tmp_path)
    found = list(_path_arguments())
    assert len(found) >= 15 and {c for c, _, _ in found} >= {"run", "sil", "sim", "report", "campaign"}
    for command, option, shown in found:
        argv = [command, option, "a\0b.csv"] if option else [command, "a\0b.csv"]
        assert main(argv) == EXIT_INPUT, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "NUL byte" in err[0] and (option or shown) in err[0], (argv, err)
    assert not any(tmp_path.iterdir())


# ---- the bus options are python-can's ------------------------------------------------------------------------


def test_bus_options_are_python_cans_own():
    """Every bus option of rig run, emulate and demo is can.cli's (same flags, same destination), so the
    two tool sets are driven alike; only CAN FD and bit timing are left out (busargs.OMITTED)."""
    import argparse

    import can.cli

    from rig.cli import busargs
    reference = argparse.ArgumentParser()
    can.cli.add_bus_arguments(reference, filter_arg=True)
    theirs = {tuple(a.option_strings): a.dest for a in reference._actions if a.option_strings and a.dest != "help"}
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name in ("run", "emulate", "demo"):
        ours = {tuple(a.option_strings): a.dest for a in sub.choices[name]._actions}
        for flags, dest in theirs.items():
            if set(flags) & set(busargs.OMITTED):
                continue
            assert ours.get(flags) == dest, (name, flags, dest)


def test_bus_options_become_the_bus_config(tmp_path):
    from rig.cli import busargs, build_parser as bp
    args = bp().parse_args(["run", "-i", "virtual", "-c", "bench", "-b", "500000", "--filter", "100:7FC", "200:7F0",
                            "--bus-kwargs", "receive_own_messages=True", "preserve_timestamps=false"])
    cfg = busargs.bus_config(args)
    assert (cfg.interface, cfg.channel, cfg.bitrate) == ("virtual", "bench", 500_000)
    assert cfg.filters == ((0x100, 0x7FC), (0x200, 0x7F0))
    assert dict(cfg.options) == {"receive_own_messages": True, "preserve_timestamps": False}
    assert busargs.bus_config(bp().parse_args(["run", "--bus", "virtual:bench", "-b", "500000", "--filter", "100:7FC",
                                               "200:7F0", "--bus-kwargs", "receive_own_messages=True",
                                               "preserve_timestamps=false"])) == cfg


# ---- library code logs, the CLI prints ---------------------------------------------------------------------

LIBRARY = ("sim", "firmware_proto", "validation", "rig", "runformat", "rollover")


def prints_outside_main(source: str) -> list[int]:
    """Line numbers of print() calls outside a function named main (a module's own `python -m` CLI)."""
    import ast

    lines = []

    def visit(node, in_main: bool):
        for child in ast.iter_child_nodes(node):
            inside = in_main or (isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) and child.name == "main")
            if (isinstance(child, ast.Call) and isinstance(child.func, ast.Name) and child.func.id == "print"
                    and not in_main):
                lines.append(child.lineno)
            visit(child, inside)
    visit(ast.parse(source), False)
    return lines


def test_the_print_finder_finds_a_print():
    """The check below would catch a library print (and lets a module's own main() print)."""
    assert prints_outside_main("def f():\n    print('x')\n") == [2]
    assert prints_outside_main("def main():\n    print('x')\n") == []


def test_library_modules_do_not_print():
    found = {}
    for package in LIBRARY:
        for path in (REPO / package).rglob("*.py"):
            if path.is_relative_to(REPO / "rig" / "cli"):
                continue  # the CLI parses arguments and prints
            lines = prints_outside_main(path.read_text(encoding="utf-8"))
            if lines:
                found[str(path.relative_to(REPO))] = lines
    assert found == {}


def test_verbosity_chooses_the_level_of_the_project_loggers(capsys):
    import logging

    from rig.cli import setup_logging
    log = logging.getLogger("rig.hil.session")
    before = (logging.getLogger("rig").handlers[:], logging.getLogger("rig").propagate)
    for verbosity, shown in ((0, {"info", "warning"}), (-1, {"warning"}), (-2, set()), (1, {"debug", "info", "warning"})):
        restore = setup_logging(verbosity)
        try:
            log.debug("debug")
            log.info("info")
            log.warning("warning")
        finally:
            restore()
        err = capsys.readouterr().err
        assert {w for w in ("debug", "info", "warning") if w in err} == shown, (verbosity, err)
    assert (logging.getLogger("rig").handlers, logging.getLogger("rig").propagate) == before


# ---- names taken from data choose no paths ------------------------------------------------------------------


def _car_named(name: str):
    import dataclasses

    import sim
    return dataclasses.replace(sim.load_preset("scale10"), name=name)


@pytest.mark.slow
def test_identify_names_its_output_after_a_safe_car_name(tmp_path, monkeypatch, capsys):
    """A run.json whose car is named '../../x' used to write ../../x_identified.toml."""
    run = make_run(tmp_path / "runs" / "run1", nominal_params=_car_named("../../x"))
    work = tmp_path / "a" / "b" / "work"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    before = tree(tmp_path)
    assert main(["identify", str(run), "--params", "roll_stiffness"]) == 0
    new = {k for k, v in tree(tmp_path).items() if before.get(k) != v}
    assert {k for k in new if not k.startswith("a/b/work")} <= {"a", "a/b"}, new  # directories' mtimes only
    assert (work / "x_identified.toml").is_file() and (work / "x_identified.json").is_file()


def test_tune_names_its_output_after_a_safe_car_name(tmp_path, monkeypatch):
    """A car file whose name is an absolute path used to write outside runs/tune."""
    import sim
    outside = tmp_path / "outside"
    outside.mkdir()
    car_file = tmp_path / "car.toml"
    car_file.write_text(sim.params_to_toml(_car_named(str(outside / "car"))))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["tune", "--car", str(car_file), "--loop", "ltr"]) == 0
    assert list(outside.iterdir()) == []
    written = sorted(p.name for p in (work / "runs" / "tune").iterdir())
    assert len(written) == 2 and all(n.startswith("tmp_") or "outside_car" in n for n in written), written


@pytest.mark.parametrize("name, safe", [("../../x", "x"), ("/tmp/abs", "tmp_abs"), ("..", "unnamed"), ("", "unnamed"),
                                        ("a b/c\\d", "a_b_c_d"), (".hidden", "hidden"), ("scale10", "scale10"),
                                        ("x" * 300, "x" * 80), ("car\x00name", "car_name")])
def test_safe_name(name, safe):
    from rig.cli.options import inside, safe_name
    assert safe_name(name) == safe
    inside(Path("/tmp/root"), safe_name(name))  # stays inside


def test_inside_refuses_a_path_out():
    """The guard the safe names pass through would catch one that was not safe."""
    from rig.cli.options import inside
    with pytest.raises(ValueError):
        inside(Path("/tmp/root"), "../x")
    with pytest.raises(ValueError):
        inside(Path("/tmp/root"), "/etc/x")


@pytest.mark.parametrize("table, text, says", [
    ("loop.budget", "[loop.budget]\nmax_consecutive_overruns = 1000000\n", "loop.budget.max_consecutive_overruns"),
    ("loop.budget", "[loop.budget]\nmax_p99_latency_s = inf\n", "loop.budget.max_p99_latency_s"),
    ("loop.realtime", "[loop.realtime]\ncpu = 100000\n", "loop.realtime.cpu"),
    ("loop.realtime", "[loop.realtime]\npriority = -1\n", "loop.realtime.priority"),
])
def test_nested_loop_tables_are_bounded_too(table, text, says, tmp_path, capsys):
    path = tmp_path / "rig.toml"
    path.write_text(text)
    assert main(["run", "--config", str(path)]) == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err and "Traceback" not in err, err


@pytest.mark.parametrize("text, says", [("plant_rate_hz = 1e9\n", "plant_rate_hz"), ("max_lag_s = inf\n", "max_lag_s"),
                                        ("rate_scale = 1e-9\n", "rate_scale"),
                                        ("initial_speed_mps = 1e300\n", "initial_speed_mps")])
def test_emulator_config_values_are_bounded(text, says, tmp_path, capsys):
    path = tmp_path / "emu.toml"
    path.write_text(text)
    assert main(["emulate", "--bus", "virtual:x", "--config", str(path)]) == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err and "Traceback" not in err, err


@pytest.mark.parametrize("mode", [[], ["--sweep"], ["--compare"]], ids=["single", "sweep", "compare"])
@pytest.mark.parametrize("rate", ["1e9", "1e-6"])
def test_a_controller_config_rate_that_would_hang_sil_is_refused(rate, mode, tmp_path, monkeypatch, capsys):
    import re

    import rig.control
    text = (Path(rig.control.__file__).parent / "defaults.toml").read_text()
    path = tmp_path / "ctrl.toml"
    path.write_text(re.sub(r"(?m)^rate_hz\s*=.*$", f"rate_hz = {rate}", text))
    monkeypatch.chdir(tmp_path)
    with deadline(ROW_TIMEOUT_S):
        assert main(["sil", "--config", str(path), *mode]) == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "rate_hz" in err and "ctrl.toml" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ctrl.toml"]


@pytest.mark.parametrize("rate, argv, says", [
    ("1e9", ["tune"], "rate_hz must be a finite number in [10, 10000] Hz"),  # was taken: only `rig sil` checked
    ("5", ["tune"], "rate_hz must be a finite number in [10, 10000] Hz"),
    ("5000", ["sil", "--car", "scale10"], "rate_hz 5000 Hz on suv is 15811.4 Hz on scale10"),  # fine on the SUV
], ids=["tune-high", "tune-low", "sil-scaled"])
def test_a_controller_file_rate_is_bounded_for_every_command(rate, argv, says, tmp_path, monkeypatch, capsys):
    import re

    import rig.control
    text = (Path(rig.control.__file__).parent / "defaults.toml").read_text()
    path = tmp_path / "ctrl.toml"
    path.write_text(re.sub(r"(?m)^rate_hz\s*=.*$", f"rate_hz = {rate}", text))
    monkeypatch.chdir(tmp_path)
    with deadline(ROW_TIMEOUT_S):
        assert main([*argv, "--config", str(path)]) == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err and "ctrl.toml" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ctrl.toml"]


@pytest.mark.slow
def test_a_run_that_fails_exits_1_not_2(tmp_path, monkeypatch, capsys):
    """No car on the bus: good input, a failed run (exit 1), and its record is kept."""
    import uuid
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[session]\nconnect_timeout_s = 0.1\n")
    monkeypatch.chdir(tmp_path)
    code = main(["run", "-i", "virtual", "-c", f"nocar-{uuid.uuid4().hex[:8]}", "--config", str(cfg),
                 "--rt-priority", "0", "--runs-dir", str(tmp_path / "runs")])
    assert code == 1
    assert "no car on the bus" in capsys.readouterr().out
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert json.loads((run_dir / "run.json").read_text())["status"].startswith("aborted: no car on the bus")


def test_a_run_failed_error_is_one_line_and_exit_1(monkeypatch, capsys, tmp_path):
    import rig.cli.tune_cmd
    from rig.control.tuning import NoUltimateGain

    def no_boundary(*args, **kwargs):
        raise NoUltimateGain("the loop's phase never crosses -180 deg: no ultimate gain")
    monkeypatch.setattr(rig.cli.tune_cmd, "tune", no_boundary)
    assert main(["tune", "--out", str(tmp_path / "t.toml")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("rig tune: failed: ") and "no ultimate gain" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "t.toml").exists()


# ---- one project error base ---------------------------------------------------------------------------------


def project_exceptions() -> dict[str, type]:
    """Every exception class defined in the project's packages (their modules imported)."""
    import importlib
    import inspect
    import pkgutil

    found = {}
    for package in ("rollover", *LIBRARY):
        pkg = importlib.import_module(package)
        for info in pkgutil.walk_packages(pkg.__path__, f"{package}."):
            if info.name.endswith(".__main__"):  # `python -m` entry points run when imported
                continue
            module = importlib.import_module(info.name)
            for name, obj in vars(module).items():
                if (inspect.isclass(obj) and issubclass(obj, BaseException) and obj.__module__ == info.name):
                    found[f"{info.name}.{name}"] = obj
    return found


def test_every_project_exception_derives_from_the_one_base():
    from rollover.errors import InputError, ProjectError, RunFailed
    found = project_exceptions()
    assert len(found) >= 13, sorted(found)  # the ten bad-output kinds, the base and its two kinds
    assert [n for n, cls in found.items() if not issubclass(cls, ProjectError)] == []
    assert [n for n, cls in found.items() if cls is not ProjectError and not issubclass(cls, (InputError, RunFailed))] == []


def test_the_base_check_would_catch_a_stray_exception(monkeypatch):
    import rig.hil.session
    from rollover.errors import ProjectError

    class Stray(ValueError):
        pass
    Stray.__module__ = "rig.hil.session"
    monkeypatch.setattr(rig.hil.session, "Stray", Stray, raising=False)
    assert any(not issubclass(cls, ProjectError) for cls in project_exceptions().values())


def _wrapped_interrupt(args):
    """What numba's dispatcher raises when Ctrl-C lands while it unpickles a cached function."""
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as exc:
        raise SystemError("CPUDispatcher(<function run_one>) returned a result with an exception set") from exc


def test_an_interrupt_wrapped_by_a_compiled_extension_is_a_clean_exit(monkeypatch, capsys):
    import rig.cli as cli
    import rig.cli.sim_cmd as sim_cmd
    monkeypatch.setattr(sim_cmd, "run", _wrapped_interrupt)
    assert cli.main(["sim", "--car", "suv"]) == cli.EXIT_INTERRUPTED
    err = capsys.readouterr().err
    assert err.strip() == "rig sim: interrupted" and "Traceback" not in err


def test_only_an_interrupt_in_the_chain_counts_as_one():
    from rig.cli import caused_by_interrupt
    try:
        _wrapped_interrupt(None)
    except SystemError as exc:
        wrapped = exc
    assert caused_by_interrupt(wrapped) and caused_by_interrupt(KeyboardInterrupt())
    assert not caused_by_interrupt(SystemError("a real bug")) and not caused_by_interrupt(ValueError())
    # a broken variant that looks at the exception alone, not its chain, misses the wrapped interrupt
    assert not isinstance(wrapped, KeyboardInterrupt)


def test_a_real_bug_still_raises_with_its_traceback(monkeypatch):
    import rig.cli as cli
    import rig.cli.sim_cmd as sim_cmd

    def bug(args):
        raise SystemError("a real bug")
    monkeypatch.setattr(sim_cmd, "run", bug)
    with pytest.raises(SystemError, match="a real bug"):
        cli.main(["sim", "--car", "suv"])
