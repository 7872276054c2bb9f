"""``sweep --workers auto`` and the note for worker counts that cannot gain
(warp_metaboly.sweep_plan.choose_workers)."""
import os

import pytest

from warp_metaboly.sweep import load_sweep
from warp_metaboly.sweep_plan import WORKERS_MIN_SECONDS, choose_workers

HERE = os.path.join(os.path.dirname(__file__), "..", "sweeps")


@pytest.fixture(scope="module")
def quick():
    return load_sweep(os.path.join(HERE, "quick.toml"))


@pytest.fixture(scope="module")
def phase():
    return load_sweep(os.path.join(HERE, "phase_confinement_friction.toml"))


def test_auto_keeps_a_short_sweep_in_this_process(quick):
    n, note = choose_workers(quick, "cpu", "auto", cores=2)
    assert n is None and "this process" in note


def test_auto_shares_a_long_cpu_sweep_over_the_cores(phase):
    n, note = choose_workers(phase, "cpu", "auto", cores=2)
    assert n == 2 and "2 worker processes" in note
    assert choose_workers(phase, "cpu", "auto", cores=1)[0] is None
    n8, _ = choose_workers(phase, "cpu", "auto", cores=8)
    assert n8 == 8
    assert choose_workers(phase, "cuda:0", "auto")[0] is None     # one device: no workers


def test_explicit_workers_are_kept_with_a_note_where_they_cannot_gain(quick, phase):
    n, note = choose_workers(quick, "cpu", 2, cores=2)
    assert n == 2 and "unlikely to gain" in note and "auto" in note
    n, note = choose_workers(quick, "cpu", 32, cores=2)
    assert n == 32 and "batch(es) for 32 workers" in note
    assert choose_workers(phase, "cpu", 2, cores=2) == (2, None)
    assert choose_workers(quick, "cpu", None) == (None, None)
    assert WORKERS_MIN_SECONDS > 30


def test_the_cli_takes_auto_or_a_count():
    from warp_metaboly.cli import build_parser
    p = build_parser()
    assert p.parse_args(["sweep", "s.toml", "--out", "x.zarr", "--workers", "auto"]).workers == "auto"
    assert p.parse_args(["sweep", "s.toml", "--out", "x.zarr", "--workers", "3"]).workers == 3
    with pytest.raises(SystemExit):
        p.parse_args(["sweep", "s.toml", "--out", "x.zarr", "--workers", "many"])
