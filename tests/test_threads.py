"""simulate from several threads of one process: runs on one device take turns.

Warp's graph capture is per device: without the device lock two threads' runs recorded into
each other's graphs (errors, or other numbers with none; 5 of 5 tries of this very test's
scene on this CPU before the lock came in)."""
import threading
import time

import numpy as np

from warp_metaboly.params import Cell, Numerics
from warp_metaboly.simulate import simulate
from warp_metaboly.warpinit import device_lock

NUM = Numerics(n_el=6, steps_per_cycle=20, cycles=1.0, output_every=2,
               squeeze_cycles=0.25, ramp_cycles=0.25)
GROUPS = ([Cell(confinement=1.0), Cell()], [Cell(confinement=0.875), Cell(confinement=1.375)])


def _same(a, b):
    return (np.array_equal(a.t, b.t) and np.array_equal(a.status, b.status)
            and all(np.array_equal(a.obs[k], b.obs[k], equal_nan=True) for k in a.obs)
            and all(np.array_equal(a.fields[k], b.fields[k], equal_nan=True) for k in a.fields))


def test_concurrent_runs_give_the_serial_numbers():
    serial = [simulate(g, NUM, device="cpu") for g in GROUPS]
    for _ in range(2):
        out, errors = [None] * len(GROUPS), []

        def work(k):
            try:
                out[k] = simulate(GROUPS[k], NUM, device="cpu")
            except Exception as e:      # reported below: a thread's exception is not raised
                errors.append(e)
        threads = [threading.Thread(target=work, args=(k,)) for k in range(len(GROUPS))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors, errors
        assert all(_same(o, s) for o, s in zip(out, serial))


def test_a_run_waits_while_its_device_is_held():
    first_step = []

    def work():
        simulate(GROUPS[0], NUM, device="cpu",
                 on_progress=lambda done, total: first_step.append(time.monotonic()))
    lock = device_lock("cpu")
    assert lock is device_lock("cpu")       # one lock per device, whatever the call site
    with lock:
        with lock:                          # re-entrant in its own thread
            t = threading.Thread(target=work)
            t.start()
            time.sleep(0.5)
            released = time.monotonic()
    t.join()
    assert first_step and min(first_step) >= released
