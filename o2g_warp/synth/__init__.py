"""o2g_warp.synth."""
