"""store.store_lock: one writer at a time, however many processes start at the same instant,
and a left-behind lock is taken over only when its owner is provably gone."""
import json
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import time

import pytest

from warp_metaboly.store import StoreLockedError, store_lock


class _CreateThenWriteLock:
    """The lock as it was before flock (O_EXCL create, then write the owner; an empty file is
    taken for stale): the control that shows the race below finds an overlap when there is
    one."""

    def __init__(self, path):
        self.path = os.fspath(path) + ".lock"

    def __enter__(self):
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    with open(self.path, encoding="utf-8") as f:
                        owner = json.load(f)
                except (OSError, ValueError):
                    owner = {}
                if not owner:
                    try:
                        os.remove(self.path)
                    except FileNotFoundError:
                        pass
                    continue
                raise StoreLockedError("held") from None
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump({"host": socket.gethostname(), "pid": os.getpid()}, f)
            return self
        raise StoreLockedError("held")

    def __exit__(self, *exc):
        try:
            os.remove(self.path)
        except FileNotFoundError:
            pass


def _racer(kind, store, marker, barrier, rounds, out):
    """``rounds`` times: start with the others (barrier), try the lock; inside, claim the
    marker with O_EXCL (a second holder finds it taken: an overlap) and hold a moment."""
    lock = store_lock if kind == "flock" else _CreateThenWriteLock
    entered = overlaps = refused = 0
    for _ in range(rounds):
        barrier.wait()
        try:
            with lock(store):
                entered += 1
                try:
                    fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
                except FileExistsError:
                    overlaps += 1
                    time.sleep(0.0005)
                else:
                    time.sleep(0.0005)
                    os.close(fd)
                    os.remove(marker)
        except StoreLockedError:
            refused += 1
        barrier.wait()
    out.put((entered, overlaps, refused))


def _race(tmp_path, n_procs, rounds, kind="flock"):
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(n_procs)
    out = ctx.Queue()
    store, marker = str(tmp_path / "s.zarr"), str(tmp_path / "inside")
    procs = [ctx.Process(target=_racer, args=(kind, store, marker, barrier, rounds, out))
             for _ in range(n_procs)]
    for p in procs:
        p.start()
    res = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=30)
        assert p.exitcode == 0
    assert not os.path.exists(store + ".lock")
    return [sum(r[i] for r in res) for i in range(3)]


@pytest.mark.parametrize("n_procs", [2, 4])
def test_racing_processes_never_overlap(tmp_path, n_procs):
    """500 rounds of n processes released at once: 0 overlaps; every round someone got in,
    and the others were refused (they did meet at the lock)."""
    rounds = 500
    entered, overlaps, refused = _race(tmp_path, n_procs, rounds)
    assert overlaps == 0
    assert entered >= rounds
    assert entered + refused == n_procs * rounds
    assert refused > 0


def test_the_race_finds_the_overlaps_of_a_create_then_write_lock(tmp_path):
    """Control: the same race against the lock this one replaced has processes inside
    together (measured: in most races of 100 rounds; on a 2-core machine busy with another
    run, one race found none, so up to 5 races are run)."""
    for _ in range(5):
        entered, overlaps, refused = _race(tmp_path, 4, 100, kind="create-then-write")
        if overlaps > 0:
            break
    assert overlaps > 0


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_lock_left_by_a_dead_process_of_this_host_is_taken_over(tmp_path):
    store = str(tmp_path / "s.zarr")
    for record in ({"host": socket.gethostname(), "pid": _dead_pid()}, None, "garbage"):
        with open(store + ".lock", "w") as f:
            if record is not None:
                f.write(record if isinstance(record, str) else json.dumps(record))
        with store_lock(store):
            with open(store + ".lock") as f:
                assert json.load(f) == {"host": socket.gethostname(), "pid": os.getpid()}
        assert not os.path.exists(store + ".lock")


def test_a_lock_of_another_host_or_of_a_running_pid_is_never_taken(tmp_path):
    store = str(tmp_path / "s.zarr")
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        for record, words in (({"host": "elsewhere.example", "pid": _dead_pid()}, "another host"),
                              ({"host": socket.gethostname(), "pid": sleeper.pid}, "running")):
            with open(store + ".lock", "w") as f:
                json.dump(record, f)
            with pytest.raises(StoreLockedError, match=words) as e:
                with store_lock(store):
                    pass
            assert str(record["pid"]) in str(e.value) and record["host"] in str(e.value)
            with open(store + ".lock") as f:
                assert json.load(f) == record          # left as it was
    finally:
        sleeper.kill()
        sleeper.wait()


def _hold(store, ready, release):
    with store_lock(store):
        ready.set()
        release.wait(30)


def test_a_live_holder_is_named_and_its_lock_survives_a_refused_writer(tmp_path):
    store = str(tmp_path / "s.zarr")
    ctx = mp.get_context("spawn")
    ready, release = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold, args=(store, ready, release))
    p.start()
    try:
        assert ready.wait(60)
        with pytest.raises(StoreLockedError, match=f"being written by pid {p.pid} on "
                                                   f"{socket.gethostname()}"):
            with store_lock(store):
                pass
        assert os.path.exists(store + ".lock")
    finally:
        release.set()
        p.join(30)
    with store_lock(store):                      # released: free again
        pass
