"""Configuration of the export stage (``[export]`` table of the presets)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

FORMATS = ("usdc", "usda", "usdz", "glb", "dsm", "ortho", "las", "obj", "3dtiles")
"""Output formats the export stage writes."""


@dataclass
class ExportConfig:
    """What ``o2g export`` writes and checks.

    Attributes:
        formats: Subset of :data:`FORMATS`. ``usdz`` packages the first of
            ``usdc``/``usda`` written (a ``usdc`` is written for it if neither is asked
            for). ``dsm``: the surface heights as a Cloud-Optimised GeoTIFF; ``ortho``: a
            true orthophoto (RGBA COG) rendered top-down from the textured mesh; ``las``:
            the fused MVS cloud (``mvs/points.ply``) as LAS 1.4; ``obj``: the textured mesh
            as OBJ/MTL with a JSON placement sidecar; ``3dtiles``: a 3D Tiles 1.1 tileset
            (``3dtiles/tileset.json``, one GLB per geometry tile under a decimated root,
            placed in ECEF for real scenes). Rasters and points are in the scene's
            CRS (UTM + ellipsoidal height for real scenes, a local engineering CRS for
            synthetic ones).
        payloads: One USD layer per tile, loaded as a payload (large cities open unloaded).
        texture: ``auto`` (refined texture, else the base texture, else untextured),
            ``refined``/``base`` (that texture, an error when missing) or ``none``.
        cameras: Export the satellite cameras of ``sparse/``.
        test_cameras: Export the held-out test cameras of ``gt/test/cameras.json``.
        crease_deg: Normals are smoothed across edges flatter than this (degrees).
        validate: Run pxr's validators on every USD output; errors fail the stage.
        fail_on_warnings: Treat validator warnings as errors too.
        blender_check: Import the USD and GLB into Blender (``bpy``) and render a
            preview; fails when bpy is missing or what Blender sees differs from ours.
        preview_size: (width, height) of the Blender preview (pixels).
        preview_samples: Cycles samples per pixel of the preview.
        raster_gsd_m: Cell size of the DSM and orthophoto GeoTIFFs (metres).
        tiles_coarse_ratio: Share of each tile's faces the coarse root level of the 3D Tiles
            output keeps, in (0, 1].
    """

    formats: tuple[str, ...] = ("usdc", "usdz", "glb", "dsm", "ortho", "las", "obj", "3dtiles")
    payloads: bool = False
    texture: Literal["auto", "refined", "base", "none"] = "auto"
    cameras: bool = True
    test_cameras: bool = True
    crease_deg: float = 40.0
    validate: bool = True
    fail_on_warnings: bool = False
    blender_check: bool = False
    preview_size: tuple[int, int] = (160, 120)
    preview_samples: int = 8
    raster_gsd_m: float = 0.5
    tiles_coarse_ratio: float = 0.25

    def __post_init__(self) -> None:
        bad = [f for f in self.formats if f not in FORMATS]
        if bad or not self.formats:
            raise ValueError(f"formats must be a non-empty subset of {FORMATS}, got "
                             f"{list(self.formats)}")
        if len(set(self.formats)) != len(self.formats):
            raise ValueError(f"formats lists a format twice: {list(self.formats)}")
        if not 0.0 <= self.crease_deg <= 180.0:
            raise ValueError(f"crease_deg must be in [0, 180], got {self.crease_deg}")
        if not self.raster_gsd_m > 0:
            raise ValueError(f"raster_gsd_m must be > 0, got {self.raster_gsd_m}")
        if not 0.0 < self.tiles_coarse_ratio <= 1.0:
            raise ValueError(f"tiles_coarse_ratio must be in (0, 1], got "
                             f"{self.tiles_coarse_ratio}")
        if min(self.preview_size) < 8 or self.preview_samples < 1:
            raise ValueError("preview_size needs >= 8 pixels a side and preview_samples >= 1")

    def footprint(self) -> dict[str, float]:
        """Lower bounds of the bytes the stage holds, by setting."""
        w, h = self.preview_size
        return {"preview_size (one float32 RGBA preview)": 16.0 * float(w) * float(h)}
