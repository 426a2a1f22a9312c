"""o2g_warp.engine."""
