"""Appearance stage: Warp rasterizer (:mod:`.raster`), texture painting (:mod:`.paint`),
restorer refinement (:mod:`.refine`) over pseudo drone views (:mod:`.pseudo_views`), the
stage pipeline (:mod:`.pipeline`) and :func:`.render.render_mesh` for other stages.
"""
