"""Warp kernels (installed as ``o2g_warp.kernels``): funcs, structs and kernels only."""
