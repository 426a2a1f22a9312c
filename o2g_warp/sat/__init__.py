"""o2g_warp.sat."""
