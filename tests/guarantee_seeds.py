"""Valid seed files of every reader and how to read each (for the fuzz test's child)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def make_seed(kind: str, work: Path) -> Path:
    """Write a valid input of reader ``kind`` under ``work``; returns the file to mutate."""
    rng = np.random.default_rng(0)
    if kind in ("image", "tiff"):
        from PIL import Image

        path = work / ("view.png" if kind == "image" else "view.tif")
        if kind == "image":
            Image.fromarray(rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)).save(path)
        else:
            import rasterio

            with rasterio.open(path, "w", driver="GTiff", width=32, height=24, count=3,
                               dtype="uint16") as ds:
                ds.write(rng.integers(0, 4000, (3, 24, 32), dtype=np.uint16))
        return path
    if kind in ("ply", "ply_ascii"):
        from o2g_warp.pointcloud import PointCloud, write_ply

        path = work / "cloud.ply"
        pc = PointCloud(rng.normal(size=(20, 3)), rng.integers(0, 256, (20, 3)).astype(np.uint8))
        if kind == "ply":
            write_ply(path, pc)
        else:
            rows = "".join(f"{x} {y} {z} {r} {g} {b}\n" for (x, y, z), (r, g, b)
                           in zip(pc.xyz, pc.rgb, strict=True))
            path.write_text("ply\nformat ascii 1.0\nelement vertex 20\nproperty float x\n"
                            "property float y\nproperty float z\nproperty uchar red\n"
                            "property uchar green\nproperty uchar blue\nend_header\n" + rows)
        return path
    if kind == "las":
        import laspy

        h = laspy.LasHeader(point_format=2, version="1.2")
        las = laspy.LasData(h)
        las.x, las.y, las.z = rng.uniform(0, 9, 10), rng.uniform(0, 9, 10), rng.uniform(0, 1, 10)
        path = work / "cloud.las"
        las.write(path)
        return path
    if kind == "satnerf":
        from PIL import Image

        Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(work / "a.png")
        rpc = {k: 1.0 for k in ("row_offset", "row_scale", "col_offset", "col_scale",
                                "lat_offset", "lat_scale", "lon_offset", "lon_scale",
                                "alt_offset", "alt_scale")}
        for k in ("row_num", "row_den", "col_num", "col_den"):
            rpc[k] = [1.0] + [0.0] * 19
        path = work / "a.json"
        path.write_text(json.dumps({"img": "a.png", "width": 64, "height": 48, "rpc": rpc,
                                    "acquisition_date": "20150101120000",
                                    "keypoints": {"2d_coordinates": [[1.0, 2.0]],
                                                  "pts3d_indices": [0]}}))
        return path
    if kind in ("colmap", "colmap_images"):
        from o2g_warp.cameras import PinholeCamera
        from o2g_warp.colmap_io import write_model

        cams = [PinholeCamera(np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]]), np.eye(3),
                              np.array([i, 0.0, 50.0]), 64, 48, f"v{i}.png") for i in range(2)]
        write_model(work / "model", cams, rng.normal(size=(6, 3)))
        return work / "model" / ("cameras.bin" if kind == "colmap" else "images.bin")
    if kind == "onnx":
        import onnx
        from onnx import TensorProto, helper

        shape = ["N", 3, "H", "W"]
        g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, shape)])
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        m.ir_version = 8
        path = work / "r.onnx"
        onnx.save(m, str(path))
        return path
    if kind == "checkpoint":
        import torch

        model = torch.nn.Linear(2, 2)
        path = work / "checkpoint.pt"
        torch.save({"model": model.state_dict(), "cfg": None}, path)
        return path
    raise ValueError(kind)


def read_with(kind: str, path: Path) -> None:
    """Run reader ``kind`` on ``path``; checks what a success returns."""
    if kind in ("image", "tiff"):
        from o2g_warp.images import read_image
        from o2g_warp.sat.io import read_pixels

        img = read_image(path)
        assert img.ndim == 3 and img.shape[-1] == 3 and img.dtype == np.float32
        assert read_pixels(path).ndim == 3
    elif kind in ("ply", "ply_ascii", "las"):
        from o2g_warp.pointcloud import read_points

        pc = read_points(path)
        assert len(pc) > 0 and np.all(np.isfinite(pc.xyz))
    elif kind == "satnerf":
        from o2g_warp.sat.io import read_satnerf_json

        read_satnerf_json(path, path.parent)
    elif kind in ("colmap", "colmap_images"):
        from o2g_warp.colmap_io import read_model

        cams, pts, _ = read_model(path.parent)
        assert cams and np.all(np.isfinite(pts))
    elif kind == "onnx":
        from o2g_warp.restorer.runtime import Restorer

        r = Restorer(path, tile=0)
        out = r.restore(np.full((8, 8, 3), 0.5, np.float32))
        assert out.shape == (8, 8, 3)
    elif kind == "checkpoint":
        import torch

        from o2g_warp.restorer.config import RestorerConfig
        from o2g_warp.restorer.train import load_checkpoint

        model = torch.nn.Linear(2, 2)
        # A bad checkpoint is discarded (None), never run and never raised.
        load_checkpoint(path, model, torch.optim.SGD(model.parameters(), 0.1),
                        torch.Generator(), RestorerConfig())
    else:
        raise ValueError(kind)
