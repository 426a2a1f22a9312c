"""o2g_warp.restorer."""
