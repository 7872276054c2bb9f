"""Warp densities and kernels of the step functional (installed as ``warp_metaboly.kernels``)."""
