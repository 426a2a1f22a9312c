"""Synthetic city benchmark: procedural city, Warp ray-traced views, ground truth.

Public API:

- :func:`o2g_warp.synth.city.generate_city` (seed, extent, lod) -> ``City``
- :class:`o2g_warp.synth.render.Renderer` (``.render(camera, threads, degrade, rng_seed)``),
  :class:`~o2g_warp.synth.render.SatDegradation`, :class:`~o2g_warp.synth.render.RayCaster`
- :mod:`o2g_warp.synth.protocol`: satellite and test cameras of a preset (supplement C.1)
- :func:`o2g_warp.synth.scene.write_workspace` (preset or config, folder) -> workspace
"""
