"""Scene workspace layout: the one module that knows file and folder names.

A workspace is one folder per scene::

    WS/
      geo.json              local ENU frame (origin lat/lon/alt, EPSG of a metric CRS or "none")
      images/               input views, as named in the COLMAP model
      sparse/               COLMAP model (cameras, images, points3D), pycolmap binary format
      views.json            per-image metadata (sun angles, date, split, GSD)
      gt/                   ground truth, kept apart (synthetic scenes and evaluation only)
      mvs/ geometry/ texture/ export/ eval/   one folder per stage, each with manifest.json
                            and log.txt
      .o2g/                 stage locks and markers of stage runs that have not finished

Every other module asks a :class:`Workspace` for paths; nothing else spells a file name.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from o2g_warp.errors import InputError
from o2g_warp.stages_registry import STAGES

MANIFEST = "manifest.json"
"""File name of a stage's manifest (:mod:`o2g_warp.manifest`), last written of its outputs."""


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

    @property
    def gt_point_labels(self) -> Path:
        """Per-point labels of ``gt_points`` (``.npz``: ``object``, ``material``, same order)."""
        return self.gt_dir / "point_labels.npz"

    @property
    def gt_preview(self) -> Path:
        """Overview picture of a synthetic scene (DSM, ids, a few views)."""
        return self.gt_dir / "preview.png"

    @property
    def gt_test_depth_dir(self) -> Path:
        """Ground-truth depth of the held-out test views (``<image stem>.npy``)."""
        return self.gt_test_dir / "depth"

    @property
    def eval_figures_dir(self) -> Path:
        """Pictures referenced by the evaluation report."""
        return self.root / "eval" / "figures"

    # Stage folders ------------------------------------------------------------------------
    def stage_dir(self, stage: str) -> Path:
        """Output folder of a stage.

        Args:
            stage: One of :data:`o2g_warp.stages_registry.STAGES`.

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
        return self.stage_dir(stage) / MANIFEST

    def stage_log(self, stage: str) -> Path:
        """``log.txt`` of a stage: what each run said, appended run after run."""
        return self.stage_dir(stage) / "log.txt"

    @property
    def state_dir(self) -> Path:
        """Stage locks and unfinished-run markers (kept out of the stage folders, which a
        stage may replace as a whole).
        """
        return self.root / ".o2g"

    def lock_file(self, stage: str) -> Path:
        """Lock of one stage (held with ``flock`` while the stage runs; JSON of the holder)."""
        return self.state_dir / f"{stage}.lock"

    def unfinished_marker(self, stage: str) -> Path:
        """Present from the start of a stage's work until its manifest is written (JSON of
        the run: pid, host, start time).
        """
        return self.state_dir / f"{stage}.unfinished"

    def stage_write_dirs(self, stage: str) -> list[Path]:
        """Folders a stage writes into (its own folder first)."""
        if stage == "synth":
            return [self.stage_dir("synth"), self.images_dir, self.sparse_dir, self.gt_dir,
                    self.gt_depth_dir, self.gt_test_dir, self.gt_test_images_dir,
                    self.gt_test_depth_dir]
        if stage == "cameras":
            return [self.stage_dir("cameras"), self.images_dir, self.sparse_dir,
                    self.cameras_rpc_dir]
        sub = {"mvs": [self.mvs_depth_dir, self.mvs_partial_dir],
               "geometry": [self.geometry_tiles_dir, self.geometry_pictures_dir,
                            self.geometry_baselines_dir],
               "texture": [self.texture_views_dir, self.texture_test_views_dir,
                           self.texture_partial_dir, self.texture_pictures_dir],
               "eval": [self.eval_figures_dir]}.get(stage, [])
        return [self.stage_dir(stage), *sub]

    def check_inside(self, *paths: Path) -> None:
        """Refuse paths that would lead out of the workspace or are files where folders
        belong.

        Args:
            paths: Folders under :attr:`root` that a stage is about to write into.

        Raises:
            InputError: A path, or a folder between the root and it, is a symbolic link
                whose target lies outside the workspace, or is not a folder.
        """
        for path in paths:
            cur = self.root
            for part in path.relative_to(self.root).parts:
                cur = cur / part
                if cur.is_symlink():
                    target = cur.resolve()
                    if not target.is_relative_to(self.root):
                        raise InputError(cur, f"is a symbolic link to {target}, outside the "
                                              "workspace; o2g does not write or delete "
                                              "through it (replace the link by a folder)")
                if os.path.lexists(cur) and not cur.is_dir():
                    raise InputError(cur, "is a file where a folder is expected; move it "
                                          "away")

    # cameras ------------------------------------------------------------------------------
    @property
    def cameras_report(self) -> Path:
        """Fit and bundle-adjustment report of the cameras stage (JSON)."""
        return self.root / "cameras" / "report.json"

    @property
    def cameras_fit_png(self) -> Path:
        """Picture of the pinhole fit errors and tie-point errors."""
        return self.root / "cameras" / "fit_errors.png"

    @property
    def cameras_rpc_dir(self) -> Path:
        """RPC models as used (Sat-NeRF JSON, ``<image stem>.json``, pixel frame of images/)."""
        return self.root / "cameras" / "rpc"

    # mvs ----------------------------------------------------------------------------------
    @property
    def mvs_points(self) -> Path:
        """Fused MVS point cloud (PLY with colours and normals, world ENU metres)."""
        return self.root / "mvs" / "points.ply"

    @property
    def mvs_points_fused(self) -> Path:
        """The fused cloud before the learned DSM refinement (``mvs.dsm_refine``)."""
        return self.root / "mvs" / "points_fused.ply"

    @property
    def mvs_depth_dir(self) -> Path:
        """Per-view depth maps (``<image stem>.npz``: K, R, t, size, depth, height,
        confidence, views, optional planar; a swept view also its key, plane settings and
        camera, so that a later run loads it instead of sweeping it again).
        """
        return self.root / "mvs" / "depth"

    @property
    def mvs_partial_dir(self) -> Path:
        """Depth maps of the views an unfinished run has swept (``<image stem>.npz`` with a
        key of config, neighbours and image content; with an engine, ``inputs/`` and
        ``views/<stem>/`` of the view tasks), so that an interrupted stage resumes view by
        view; removed when the stage has written its outputs.
        """
        return self.root / "mvs" / "partial"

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

    @property
    def geometry_dsm_npz(self) -> Path:
        """DSM of the mesh for scenes without a CRS (``.npz``: dsm, origin, gsd, valid)."""
        return self.root / "geometry" / "dsm.npz"

    @property
    def geometry_pictures_dir(self) -> Path:
        """Pictures of the geometry stage (mesh render, height error, loss curves)."""
        return self.root / "geometry" / "pictures"

    @property
    def geometry_baselines_dir(self) -> Path:
        """Ablation meshes (naive marching cubes, Z-SDF with marching cubes) and their table."""
        return self.root / "geometry" / "baselines"

    def geometry_baseline_mesh(self, name: str) -> Path:
        """Mesh of one ablation variant (``mc128``, ``mc256``, ``zsdf_mc``), PLY."""
        return self.geometry_baselines_dir / f"{name}.ply"

    @property
    def geometry_baselines_table(self) -> Path:
        """Ablation table (Markdown) of F1 and Chamfer against the ground truth."""
        return self.geometry_baselines_dir / "table.md"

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

    @property
    def texture_partial_dir(self) -> Path:
        """Resume points of an unfinished texture run (finished phases and optimiser
        checkpoints, keyed by config and inputs); removed when the stage completes.
        """
        return self.root / "texture" / "partial"

    @property
    def texture_mtl(self) -> Path:
        """Material file of the textured OBJ (refers to ``texture.png``)."""
        return self.root / "texture" / "mesh.mtl"

    @property
    def texture_metrics(self) -> Path:
        """Texture-stage measurements (JSON): PSNR/SSIM of base and refined renders of the
        test views where ground truth exists, timings, losses.
        """
        return self.root / "texture" / "metrics.json"

    @property
    def texture_pictures_dir(self) -> Path:
        """Pictures of the texture stage (atlas, loss curves, test-view comparisons)."""
        return self.root / "texture" / "pictures"

    # export -------------------------------------------------------------------------------
    @property
    def export_dir(self) -> Path:
        """USD, USDZ and GLB outputs."""
        return self.root / "export"

    def export_usd(self, ext: str = "usdc") -> Path:
        """USD stage path for ``ext`` in {usdc, usda, usdz}."""
        return self.export_dir / f"city.{ext}"

    def export_output(self, fmt: str) -> Path:
        """Main file of an export format (see ``o2g_warp.export_config.FORMATS``)."""
        names = {"glb": "city.glb", "dsm": "dsm.tif", "ortho": "ortho.tif",
                 "las": "points.las", "obj": "city.obj",
                 "3dtiles": "3dtiles/tileset.json"}
        return self.export_dir / names[fmt] if fmt in names else self.export_usd(fmt)

    @property
    def export_glb(self) -> Path:
        """Binary glTF with embedded texture."""
        return self.export_dir / "city.glb"

    @property
    def export_texture(self) -> Path:
        """Texture copied beside the USD stage (referenced by a relative asset path)."""
        return self.export_dir / "texture.png"

    @property
    def export_tiles_dir(self) -> Path:
        """Per-tile USD layers, loaded as payloads (``tile_0000.usdc`` ...)."""
        return self.export_dir / "city_tiles"

    @property
    def export_validation(self) -> Path:
        """Validator findings on every written USD file and the GLB check (JSON)."""
        return self.export_dir / "validation.json"

    @property
    def export_blender_report(self) -> Path:
        """What Blender saw when importing the USD and the GLB (JSON)."""
        return self.export_dir / "blender_check.json"

    @property
    def export_blender_preview(self) -> Path:
        """Small Cycles render of the USD as imported by Blender (PNG)."""
        return self.export_dir / "blender_preview.png"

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

    # train-restorer (its workspace is a training run folder, not a scene) -----------------
    @property
    def restorer_dir(self) -> Path:
        """Output folder of ``o2g train-restorer`` (holds its ``manifest.json``)."""
        return self.root / "restorer"

    @property
    def restorer_manifest(self) -> Path:
        """``manifest.json`` of a training run."""
        return self.restorer_dir / MANIFEST

    @property
    def restorer_data_dir(self) -> Path:
        """Rendered training pairs, one ``city_<seed>.npz`` per city."""
        return self.restorer_dir / "data"

    @property
    def restorer_checkpoint(self) -> Path:
        """Resumable training state (model, optimiser, step, history)."""
        return self.restorer_dir / "checkpoint.pt"

    @property
    def restorer_onnx(self) -> Path:
        """The exported restorer (ONNX)."""
        return self.restorer_dir / "restorer.onnx"

    @property
    def restorer_metrics(self) -> Path:
        """Held-out metrics and run facts (JSON)."""
        return self.restorer_dir / "metrics.json"

    @property
    def restorer_loss_png(self) -> Path:
        """Loss curve and held-out PSNR picture."""
        return self.restorer_dir / "loss_curve.png"

    @property
    def restorer_samples_png(self) -> Path:
        """Held-out input / restored / target picture."""
        return self.restorer_dir / "samples.png"

    @property
    def restorer_model_card(self) -> Path:
        """Model card of the exported restorer (Markdown)."""
        return self.restorer_dir / "MODEL_CARD.md"

    def exists(self) -> bool:
        """Whether the workspace has a scene (``sparse/`` and ``images/``)."""
        return self.sparse_dir.is_dir() and self.images_dir.is_dir()
