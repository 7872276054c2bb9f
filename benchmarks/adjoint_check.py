"""tests/test_adjoint.py's speed comparison on another device: ``python benchmarks/adjoint_check.py
[DEVICE]`` (default cuda:0) computes all 11 speed gradients there and on the CPU, compares the
device's with central differences of its own forward runs (the test's criterion) and with the
CPU's, prints the table and writes adjoint_check.json into $OUT (or the working directory).
Without pytest, so that it runs on a bare device machine."""
import json, os, sys, time
import dataclasses
import types
import numpy as np
from warp_metaboly.adjoint import SCALARS, gradients, parameter_value
from warp_metaboly.params import Activation, Cell, Numerics

# the setup of tests/test_adjoint.py (without pytest)
T = types.SimpleNamespace()
T.NUM = Numerics(n_el=16, steps_per_cycle=40, cycles=1.0, output_every=40, squeeze_cycles=0.25,
                 ramp_cycles=0.25, xtol=1e-10, translation_rtol=1e-10)
ACT = Activation(wavelength=1.1)
T.CELLS = [Cell(confinement=d, activation=ACT) for d in (0.875, 1.0, 1.375, None)]
T.FD_STEP = {**dict.fromkeys(SCALARS, 1e-4), "K": 1e-3, "activation.shear": 1e-6,
             "activation.width": 1e-6, "activation.wavelength": 1e-6}
T.TOL = 1e-5


def _with(cell, name, value):
    if name.startswith("activation."):
        act = dataclasses.replace(cell.activation, **{name.split(".", 1)[1]: value})
        return dataclasses.replace(cell, activation=act)
    return dataclasses.replace(cell, **{name: value})


T._with = _with

out = {}
DEVICE = sys.argv[1] if len(sys.argv) > 1 else "cuda:0"
for dev in dict.fromkeys((DEVICE, "cpu")):
    t = time.perf_counter()
    r = gradients(T.CELLS, T.NUM, wrt=SCALARS, device=dev)
    out[dev] = {"time": time.perf_counter() - t, "value": r.value.tolist(),
                "grad": {n: r.grad[n].tolist() for n in SCALARS}}
    print(dev, "gradients", f"{out[dev]['time']:.1f} s", r.value, flush=True)
    if dev == DEVICE:
        fds = []
        for shrink in (1.0, 0.5):
            cells = [T._with(c, n, parameter_value(c, n) * (1 + s * T.FD_STEP[n] * shrink))
                     for n in SCALARS for s in (1, -1) for c in T.CELLS]
            v = gradients(cells, T.NUM, wrt=(), device=dev).value.reshape(len(SCALARS), 2, 4)
            fds.append({n: (v[k, 0] - v[k, 1]) / (2 * T.FD_STEP[n] * shrink * np.array(
                [parameter_value(c, n) for c in T.CELLS])) for k, n in enumerate(SCALARS)})
        worst = 0.0
        for n in SCALARS:
            th = np.array([parameter_value(c, n) for c in T.CELLS])
            sc = np.maximum(np.abs(fds[0][n]), 1e-2 * np.abs(r.value) / np.abs(th))
            e = np.abs(r.grad[n] - fds[0][n]) / sc
            sp = np.abs(fds[0][n] - fds[1][n]) / sc
            ok = bool(np.all(e <= T.TOL + 2 * sp))
            worst = max(worst, float(e.max()))
            print(f"{n:22s} err {np.array2string(e, precision=2)} spread "
                  f"{np.array2string(sp, precision=2)} {'ok' if ok else 'FAIL'}", flush=True)
            out[dev].setdefault("err", {})[n] = e.tolist()
        out[dev]["worst_err"] = worst
g, c = out[DEVICE], out["cpu"]
diff = max(float(np.max(np.abs(np.array(g["grad"][n]) - np.array(c["grad"][n])) /
                     np.maximum(np.abs(np.array(c["grad"][n])), 1e-300))) for n in SCALARS
           if np.any(np.array(c["grad"][n]) != 0))
print(f"max relative {DEVICE}-cpu gradient difference", diff)
out["device_cpu_max_rel_diff"] = diff
with open(os.path.join(os.environ.get("OUT", "."), "adjoint_check.json"), "w") as f:
    json.dump(out, f, indent=1)
