"""Stage scripts behind the ``o2g`` subcommands (installed as ``o2g_warp.stages``)."""
