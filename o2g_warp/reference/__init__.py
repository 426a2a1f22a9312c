"""Oracles: reference twins of the production kernels and functions, for tests and benchmarks.

Nothing in the library imports this package (``tests/test_import_graph.py`` checks). Each
module mirrors one concern, with the same conventions and outputs as the code it checks:

- :mod:`.zsdf`: NumPy float64 twins of the Z-SDF at points and a dense PyTorch twin of
  ``ZSDF.evaluate_grid`` (:mod:`o2g_warp.geometry.zsdf`);
- :mod:`.flexicubes`: a dense PyTorch twin of ``FlexiCubes.extract``, and
  :mod:`.flexicubes_kernels` the per-pair Warp kernels of its fused position kernel;
- :mod:`.losses`: the geometry loss terms one at a time, of which
  ``geometry.losses.mesh_losses`` is the fused form;
- :mod:`.tile_step`: one optimisation step of ``TileOptimizer`` in PyTorch (the speed
  yardstick of ``benchmarks/bench_geometry.py``);
- :mod:`.stereo`: a PyTorch twin of the plane-sweep NCC cost, and :mod:`.stereo_kernels` the
  unfused row sums of ``kernels.stereo.warp_row_sums``.
"""
