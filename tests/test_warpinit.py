"""Warp starts without the no-driver warning and passes any other native output on."""
import subprocess
import sys

CODE = """
import warp_metaboly.warpinit as wi
{patch}
wp = wi.init_warp()
print("devices", [str(d) for d in wp.get_devices()])
"""


def _python(code, cwd):
    # python -c puts the cwd first on sys.path: from a source checkout that is the tree, where
    # warp_metaboly.kernels does not exist (pyproject maps it from kernels/), so every child
    # runs from the test's own scratch directory (as the sweep tests' do) and imports the
    # installed package
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300, cwd=cwd)
    assert r.returncode == 0, r.stderr
    return r


def _run(cwd, patch=""):
    return _python(CODE.format(patch=patch), cwd)


def test_no_driver_warning_and_cpu_still_there(tmp_path):
    r = _run(tmp_path)
    assert "Could not find or load the NVIDIA CUDA driver" not in r.stderr
    assert "'cpu'" in r.stdout


def test_other_native_lines_are_kept(tmp_path):
    # with nothing dropped, whatever native init printed must come through: on a machine
    # without a driver that is the warning itself; with a GPU, init prints nothing to fd 2
    r = _run(tmp_path, "wi.DROPPED = ()")
    import warp as wp
    if not wp.is_cuda_available():
        assert "Could not find or load the NVIDIA CUDA driver" in r.stderr


API = """
import logging, warp as wp
wp.config.log_level = logging.INFO      # the caller's choice, which the API must keep
{call}
print("level", wp.config.log_level)
"""


def test_the_python_api_starts_warp_through_the_filter_and_keeps_the_callers_log_level(tmp_path):
    # simulate() takes its device lock first, a Simulation builds its batch first: the first
    # Warp call of either goes through init_warp, so a laptop sees no driver warning there
    calls = ["from warp_metaboly.warpinit import device_lock; device_lock('cpu')",
             "from warp_metaboly.batch import make_batch\n"
             "from warp_metaboly.params import Cell, Numerics\n"
             "make_batch([Cell()], Numerics(n_el=6), 'cpu')"]
    for call in calls:
        r = _python(API.format(call=call), tmp_path)
        assert "Could not find or load the NVIDIA CUDA driver" not in r.stderr, call
        assert "level 20" in r.stdout and "initialized" in r.stdout + r.stderr, call
