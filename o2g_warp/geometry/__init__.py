"""o2g_warp.geometry."""
