"""The study on a real Dask LocalCluster: the same table as in-process, and a killed worker loses nothing."""
import os
import signal
import socket
import time

import pytest

from rig.studies.engine import DaskEngine, InProcess
from rig.studies.monte_carlo import Study, chunks, run_study
from rig.studies.uncertainty import default_uncertainty

STUDY = Study("suv", default_uncertainty("suv"), 6, speeds_kph=(60.0,), controllers=("none", "pid-ltr"), seed=3,
              duration_s=2.0)


@pytest.fixture(scope="module")
def reference():
    return run_study(STUDY, InProcess(), chunk_size=2, progress=False)


@pytest.fixture(scope="module")
def engine():
    with DaskEngine(workers=2) as eng:
        yield eng


def _listening_addresses(pids):
    """Local addresses the given processes listen on (TCP), from /proc."""
    inodes = set()
    for pid in pids:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    out = []
    for table, family in (("/proc/net/tcp", socket.AF_INET), ("/proc/net/tcp6", socket.AF_INET6)):
        with open(table) as fh:
            for line in fh.readlines()[1:]:
                cols = line.split()
                if cols[3] == "0A" and cols[9] in inodes:  # LISTEN
                    host = bytes.fromhex(cols[1].split(":")[0])
                    out.append(socket.inet_ntop(family, host[::-1] if family == socket.AF_INET else host))
    return out


@pytest.mark.slow
def test_local_cluster_gives_the_in_process_table(engine, reference):
    assert len(engine.worker_processes) == 2
    table = run_study(STUDY, engine, chunk_size=2, progress=False)
    assert table.equals(reference)
    assert table.schema.metadata == reference.schema.metadata


@pytest.mark.slow
def test_cluster_listens_on_loopback_only(engine):
    pids = [os.getpid(), *engine.worker_processes.values()]
    pids += [p for p in engine.client.run(os.getppid).values()]  # the nannies
    addresses = _listening_addresses(pids)
    assert addresses and all(a == "127.0.0.1" for a in addresses), addresses


class KillOneWorker:
    """The engine, but once the first chunk is back it SIGKILLs a worker that has a chunk in flight."""

    def __init__(self, engine):
        self.engine, self.killed, self.lost = engine, None, []

    def map_unordered(self, fn, items):
        seen = []
        for index, rows in self.engine.map_unordered(fn, items):
            seen.append(index)
            if self.killed is None:
                busy = {w: keys for w, keys in self.engine.client.processing().items() if keys}
                assert busy, "no chunk in flight to lose"
                address, keys = next(iter(busy.items()))
                self.lost = list(keys)
                self.killed = self.engine.worker_processes[address]
                os.kill(self.killed, signal.SIGKILL)
            yield index, rows
        self.seen = seen


@pytest.mark.slow
def test_a_killed_worker_has_its_chunk_rerun(engine, reference):
    killer = KillOneWorker(engine)
    table = run_study(STUDY, killer, chunk_size=2, progress=False)
    assert killer.killed is not None and killer.lost
    assert sorted(killer.seen) == list(range(len(chunks(STUDY, 2))))   # each chunk once: none lost, none twice
    assert table.equals(reference)
    deadline = time.monotonic() + 120
    while len(engine.worker_processes) < 2 and time.monotonic() < deadline:  # the nanny starts a new one
        time.sleep(0.2)
    assert killer.killed not in engine.worker_processes.values()


@pytest.mark.slow
def test_compare_and_sweep_cases_run_on_the_cluster(engine):
    """rig sil --compare (run_sil per case, with series) and --sweep (batched chunks) through Dask."""
    from rig.studies.sil_study import Case, run_cases
    cases = [Case("suv", "jturn", 45.0, k) for k in ("none", "pid-roll")]
    for series in (True, False):
        here = run_cases(cases, executor=InProcess(), series=series, chunk_size=1)
        there = run_cases(cases, executor=engine, series=series, chunk_size=1)
        assert [c for c, _, _ in there] == cases
        assert [m for _, m, _ in there] == [m for _, m, _ in here]
    batched = run_cases(cases, executor=InProcess(), series=False)
    single = run_cases(cases, executor=InProcess(), series=True)
    for (_, b, _), (_, s, _) in zip(batched, single):
        assert b["two_wheel_lift"] == s["two_wheel_lift"]
        assert b["peak_abs_ltr"] == pytest.approx(s["peak_abs_ltr"], rel=1e-9)


@pytest.mark.parametrize("address, says", [("http://127.0.0.1:8786", "unknown address scheme 'http'"),
                                           ("127.0.0.1", "missing port number")])
def test_a_malformed_scheduler_address_is_one_input_error(address, says):
    """Was a ValueError traceback from inside distributed (exit 1)."""
    from rollover.errors import InputError
    with pytest.raises(InputError, match=f"--scheduler '{address}': {says}.*expected tcp://HOST:PORT"):
        DaskEngine(address=address, environ={})
    with pytest.raises(InputError, match="DASK_SCHEDULER_ADDRESS"):
        DaskEngine(environ={"DASK_SCHEDULER_ADDRESS": address})


@pytest.mark.slow
def test_a_scheduler_that_does_not_answer_is_one_input_error():
    """Was an OSError traceback ('Timed out trying to connect') after the timeout."""
    from rollover.errors import InputError
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]   # closed again before the connect: nothing listens there
    started = time.monotonic()
    with pytest.raises(InputError, match=f"--scheduler tcp://127.0.0.1:{port}: no Dask scheduler answered"):
        DaskEngine(address=f"tcp://127.0.0.1:{port}", environ={}, connect_timeout_s=2.0)
    assert time.monotonic() - started < 30.0
