"""Scene workspace layout: the one module that knows file and folder names.

A workspace is one folder per scene::

    WS/
      geo.json              local ENU frame (origin lat/lon/alt, EPSG of a metric CRS or "none")
      images/               input views, as named in the COLMAP model
      sparse/               COLMAP model (cameras, images, points3D), pycolmap binary format
      views.json            per-image metadata (sun angles, date, split, GSD)
      gt/                   ground truth, kept apart (synthetic scenes and evaluation only)
      mvs/ geometry/ texture/ export/ eval/   one folder per stage, each with manifest.json

Every other module asks a :class:`Workspace` for paths; nothing else spells a file name.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

STAGES: tuple[str, ...] = ("synth", "cameras", "mvs", "geometry", "texture", "export", "eval")
"""Stage names in pipeline order (``synth`` and ``cameras`` both create a workspace)."""


@dataclass(frozen=True)
class Workspace:
    """Paths of one scene workspace.

    Args:
        root: The workspace folder.
    """

    root: Path

    def __init__(self, root: str | os.PathLike[str]) -> None:
        object.__setattr__(self, "root", Path(root).expanduser().resolve())

    # Scene inputs -------------------------------------------------------------------------
    @property
    def geo_json(self) -> Path:
        """Local frame description (:mod:`o2g_warp.geo`)."""
        return self.root / "geo.json"

    @property
    def images_dir(self) -> Path:
        """Input images, file names as in the COLMAP model."""
        return self.root / "images"

    @property
    def masks_dir(self) -> Path:
        """Optional per-image validity masks (same file names as the images)."""
        return self.root / "masks"

    @property
    def sparse_dir(self) -> Path:
        """COLMAP model folder (``cameras.bin``, ``images.bin``, ``points3D.bin``)."""
        return self.root / "sparse"

    @property
    def views_json(self) -> Path:
        """Per-image metadata: sun elevation/azimuth (deg), date, split, GSD (m)."""
        return self.root / "views.json"

    # Ground truth (synthetic scenes) ------------------------------------------------------
    @property
    def gt_dir(self) -> Path:
        """Ground truth folder; never read by reconstruction stages."""
        return self.root / "gt"

    @property
    def gt_mesh(self) -> Path:
        """Ground-truth city mesh (PLY, world ENU metres)."""
        return self.gt_dir / "mesh.ply"

    @property
    def gt_points(self) -> Path:
        """Dense ground-truth point cloud of the evaluation region (PLY)."""
        return self.gt_dir / "points.ply"

    @property
    def gt_dsm(self) -> Path:
        """Ground-truth DSM raster (``.npz`` with ``dsm``, ``origin``, ``gsd``, masks)."""
        return self.gt_dir / "dsm.npz"

    @property
    def gt_depth_dir(self) -> Path:
        """Ground-truth depth per training view (``<image stem>.npy``, metres along z)."""
        return self.gt_dir / "depth"

    @property
    def gt_test_dir(self) -> Path:
        """Held-out test views: ``images/`` and ``cameras.json``."""
        return self.gt_dir / "test"

    @property
    def gt_test_images_dir(self) -> Path:
        """Images of the held-out test views."""
        return self.gt_test_dir / "images"

    @property
    def gt_test_cameras(self) -> Path:
        """Cameras of the held-out test views (:func:`o2g_warp.cameras.save_cameras`)."""
        return self.gt_test_dir / "cameras.json"

    @property
    def gt_meta(self) -> Path:
        """Synthetic scene description (preset, seed, bounds, evaluation region)."""
        return self.gt_dir / "scene.json"

    # Stage folders ------------------------------------------------------------------------
    def stage_dir(self, stage: str) -> Path:
        """Output folder of a stage.

        Args:
            stage: One of :data:`STAGES`.

        Returns:
            ``root / stage``.

        Raises:
            ValueError: For an unknown stage name.
        """
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; known: {', '.join(STAGES)}")
        return self.root / stage

    def manifest(self, stage: str) -> Path:
        """``manifest.json`` of a stage."""
        return self.stage_dir(stage) / "manifest.json"

    # mvs ----------------------------------------------------------------------------------
    @property
    def mvs_points(self) -> Path:
        """Fused MVS point cloud (PLY with colours and normals, world ENU metres)."""
        return self.root / "mvs" / "points.ply"

    @property
    def mvs_depth_dir(self) -> Path:
        """Per-view depth maps (``<image stem>.npz``: depth, confidence)."""
        return self.root / "mvs" / "depth"

    @property
    def mvs_dsm_png(self) -> Path:
        """DSM picture of the fused cloud."""
        return self.root / "mvs" / "dsm.png"

    # geometry -----------------------------------------------------------------------------
    @property
    def geometry_tiles_dir(self) -> Path:
        """One folder per tile work unit."""
        return self.root / "geometry" / "tiles"

    @property
    def geometry_mesh(self) -> Path:
        """Merged watertight mesh (PLY, world ENU metres)."""
        return self.root / "geometry" / "mesh.ply"

    @property
    def geometry_atlas(self) -> Path:
        """Mesh with UV atlas (``.npz``: vertices, faces, uvs, vmapping)."""
        return self.root / "geometry" / "atlas.npz"

    @property
    def geometry_dsm(self) -> Path:
        """DSM of the mesh (GeoTIFF where the scene has a CRS)."""
        return self.root / "geometry" / "dsm.tif"

    # texture ------------------------------------------------------------------------------
    @property
    def texture_image(self) -> Path:
        """Final texture atlas (PNG)."""
        return self.root / "texture" / "texture.png"

    @property
    def texture_base_image(self) -> Path:
        """Texture before restoration refinement (PNG), for the ablation."""
        return self.root / "texture" / "texture_base.png"

    @property
    def texture_mesh(self) -> Path:
        """Textured mesh (OBJ + MTL beside the texture)."""
        return self.root / "texture" / "mesh.obj"

    @property
    def texture_views_dir(self) -> Path:
        """Intermediate pseudo-view renders and restored targets."""
        return self.root / "texture" / "views"

    @property
    def texture_test_views_dir(self) -> Path:
        """Renders of the held-out test cameras: ``refined/`` and ``base/`` (PNG, same names
        as ``gt/test/images``).
        """
        return self.root / "texture" / "test_views"

    # export -------------------------------------------------------------------------------
    @property
    def export_dir(self) -> Path:
        """USD, USDZ and GLB outputs."""
        return self.root / "export"

    def export_usd(self, ext: str = "usdc") -> Path:
        """USD stage path for ``ext`` in {usdc, usda, usdz}."""
        return self.export_dir / f"city.{ext}"

    @property
    def export_glb(self) -> Path:
        """Binary glTF with embedded texture."""
        return self.export_dir / "city.glb"

    # eval ---------------------------------------------------------------------------------
    @property
    def eval_metrics(self) -> Path:
        """Metrics as JSON."""
        return self.root / "eval" / "metrics.json"

    @property
    def eval_report_md(self) -> Path:
        """Readable report (Markdown, pictures beside it)."""
        return self.root / "eval" / "report.md"

    @property
    def eval_report_html(self) -> Path:
        """The same report as HTML."""
        return self.root / "eval" / "report.html"

    def exists(self) -> bool:
        """Whether the workspace has a scene (``sparse/`` and ``images/``)."""
        return self.sparse_dir.is_dir() and self.images_dir.is_dir()
