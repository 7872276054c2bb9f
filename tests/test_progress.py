"""Progress and start-up of the commands: the ETA only once it means something, plain lines
when stderr is not a terminal, the kernel compile announced, one wall time per run."""
import io
import os
import re
import time

from warp_metaboly import progress as P
from warp_metaboly.warpinit import compile_notice

from helpers import TINY_SWEEP_NUMERICS


def test_eta_waits_for_enough_work_and_time():
    p = P.Progress("run", bar=False, plain=False)
    p.update(10, 1000)                       # the first report: the rate is measured from here
    t0 = p._t0
    assert p.eta(20, 1000, now=t0 + 100.0) is None        # 2 % of the work: too little
    assert p.eta(100, 1000, now=t0 + 1.0) is None         # 1 s of measurement: too short
    assert abs(p.eta(100, 1000, now=t0 + 9.0) - 90.0) < 1e-9   # 90 steps in 9 s, 900 left


def test_plain_lines_every_quarter_without_times(capsys):
    p = P.Progress("demo", bar=False)
    for k in range(1, 41):
        p(k, 40)
    p.close()
    lines = capsys.readouterr().out.splitlines()
    # the first report (the run has begun: compile and preparation are over), then quarters
    assert [ln.split("(")[1][:5].strip() for ln in lines] == ["2 %", "25 %", "50 %", "75 %",
                                                               "100 %"]
    assert lines[-1] == "demo: step 40/40 (100 %)"
    assert not any("ETA" in ln for ln in lines)            # too fast for a meaningful ETA


def test_bar_goes_to_stderr_and_ends(capsys):
    p = P.Progress("sweep", unit="point", bar=True, extra=lambda: "0 failed")
    for k in range(0, 5):
        p(k, 4)
    p.close()
    out, err = capsys.readouterr()
    assert out == "" and "4/4 points" in err and "0 failed" in err


def test_compile_notice_speaks_when_the_cache_grows(tmp_path):
    msg = io.StringIO()
    with compile_notice("cpu", cache_dir=str(tmp_path), poll=0.02, stream=msg) as n:
        time.sleep(0.1)
        assert not n.printed                              # nothing built yet: silent
        os.mkdir(tmp_path / "wp_module_abc")               # Warp starts building a module
        for _ in range(100):
            if n.printed:
                break
            time.sleep(0.02)
    assert n.printed
    assert msg.getvalue().startswith("compiling kernels for cpu, once per machine")
    quiet = io.StringIO()
    with compile_notice("cpu", cache_dir=str(tmp_path), poll=0.02, stream=quiet) as n:
        time.sleep(0.1)
    assert not n.printed and quiet.getvalue() == ""


def test_a_run_prints_one_wall_time(tmp_path, capsys):
    from warp_metaboly.cli import main
    cfg = tmp_path / "one.toml"
    cfg.write_text(TINY_SWEEP_NUMERICS + '[[cell]]\nname = "a"\nconfinement = 1.0\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "one.zarr"), "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    times = re.findall(r"\d+\.\d+ s\b", out)
    assert len(times) == 1 and "wall time" in out, out
    assert "run: step" in out                              # plain progress lines off a terminal
