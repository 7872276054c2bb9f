"""Compile every CUDA kernel variant here, on a machine without a GPU, into a Warp kernel cache
that a GPU session then loads instead of running NVRTC on device time.

    python benchmarks/precompile_cuda.py .wpcache        # then carry .wpcache.tar.xz
    # on the GPU: tar -xJf .wpcache.tar.xz && export WARP_CACHE_PATH=$PWD/.wpcache

Warp names a module by a hash of its generated code, which does not depend on the device, so
the cubin (sm_90: H100 and H200) and PTX (Warp's default PTX arch, used when the driver is
older than Warp's NVRTC) built here are the files `Module.load` looks for there. Every
variant the package can build is compiled: assemble.build over both dtypes and all feature
sets (wall / friction / plug / activity / wall profile), linalg.build, the solver's step kernels and its segment tally;
and the motor's own rule (``numerics.motor_panels``, Features.motor_split) for the default scene in
float64 (what benchmarks/gpu_smoke.py runs); its other variants compile on the GPU when asked for.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path


def main(argv: list[str]) -> int:
    root = Path(argv[0] if argv else ".wpcache").resolve()
    os.environ["WARP_CACHE_PATH"] = str(root)
    import itertools

    from warp_metaboly.warpinit import init_warp

    wp = init_warp()
    import warp._src.context as ctx

    from warp_metaboly import solver
    from warp_metaboly.kernels import assemble, linalg

    before = set(ctx.user_modules)
    for dtype in (wp.float32, wp.float64):
        for wall, friction, plug, activity, profile in itertools.product((False, True),
                                                                          repeat=5):
            if not wall and (friction or plug or profile):
                continue  # Features folds these onto the wall-free set
            assemble.build(dtype, assemble.Features(wall=wall, friction=friction, plug=plug,
                                                    activity=activity, profile=profile))
        linalg.build(dtype)
        solver._step_kernels(dtype)
    assemble.build(wp.float64, assemble.Features(wall=True, friction=True, plug=True,
                                                 activity=True, motor_split=True))
    solver._track_kernel()
    # the per-cell band and gathers are CPU variants (one thread per cell): a GPU session
    # loads them only when told to (WARP_METABOLY_BAND=cells, WARP_METABOLY_GATHER=cells);
    # a module built for a block (block_dim option) is cached for that block
    cpu_only = ("k_band_cells", "k_gather_cells", "k_gather_grad_cells")
    mods = [m for name, m in ctx.user_modules.items()
            if name not in before and m.kernels and not any(k in name for k in cpu_only)]
    ptx_arch = ctx.runtime.default_ptx_arch
    t0 = time.perf_counter()
    slow = []
    skipped = 0
    for m in mods:
        # a module already in the cache (same code hash: the same generated code) is kept,
        # so after a kernel change only the changed modules compile
        d = Path(wp.config.kernel_cache_dir) / m.get_module_identifier()
        if any(d.glob("*.sm90.cubin")) and any(d.glob(f"*.sm{ptx_arch}.ptx")):
            skipped += 1
            continue
        t = time.perf_counter()
        wp.compile_aot_module(m, arch=90, use_ptx=False)
        wp.compile_aot_module(m, arch=ptx_arch, use_ptx=True)
        dt = time.perf_counter() - t
        if dt > 5.0:
            slow.append((m.name, round(dt, 1)))
    for cu in Path(wp.config.kernel_cache_dir).glob("wp_*/*.cu"):
        cu.unlink()  # the binaries and .meta are what a load reads
    print(f"precompile_cuda: {len(mods) - skipped} of {len(mods)} modules compiled (sm_90 cubin + sm_{ptx_arch} PTX; {skipped} already cached) in "
          f"{time.perf_counter() - t0:.0f} s into {wp.config.kernel_cache_dir}; slow: {slow}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
