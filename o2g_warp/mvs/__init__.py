"""o2g_warp.mvs."""
