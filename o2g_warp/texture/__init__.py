"""o2g_warp.texture."""
