import numpy as np
import pytest
from PIL import Image

from o2g_warp import colmap_io, scene_io
from o2g_warp.cameras import PinholeCamera
from o2g_warp.errors import InputError
from o2g_warp.geo import GeoFrame
from o2g_warp.workspace import Workspace


def _cams(n: int = 3) -> list[PinholeCamera]:
    rng = np.random.default_rng(3)
    return [PinholeCamera.look_at(rng.uniform(-100, 100, 3) + np.array([0, 0, 800]), [0, 0, 0],
                                  [0, 1, 0], 30, 64, 48, f"v{i}.png") for i in range(n)]


def test_model_round_trip(tmp_path) -> None:
    cams = _cams()
    pts = np.random.default_rng(0).normal(size=(50, 3)) * 10
    cols = np.random.default_rng(1).integers(0, 255, (50, 3)).astype(np.uint8)
    colmap_io.write_model(tmp_path / "sparse", cams, pts, cols)
    back, pts2, cols2 = colmap_io.read_model(tmp_path / "sparse")
    assert [c.name for c in back] == [c.name for c in cams]
    for a, b in zip(cams, back, strict=True):
        assert np.abs(a.K - b.K).max() < 1e-12
        assert np.abs(a.R - b.R).max() < 1e-12
        assert np.abs(a.t - b.t).max() < 1e-9
        assert (a.width, a.height) == (b.width, b.height)
    order = np.lexsort(pts.T)
    order2 = np.lexsort(pts2.T)
    assert np.allclose(pts[order], pts2[order2])
    assert np.array_equal(cols[order], cols2[order2])


def test_truncated_model_is_an_error(tmp_path) -> None:
    colmap_io.write_model(tmp_path / "sparse", _cams())
    p = tmp_path / "sparse" / "images.bin"
    p.write_bytes(p.read_bytes()[:20])
    with pytest.raises(InputError, match="sparse"):
        colmap_io.read_model(tmp_path / "sparse")


def test_missing_model(tmp_path) -> None:
    with pytest.raises(InputError, match="not found"):
        colmap_io.read_model(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a COLMAP model"):
        colmap_io.read_model(tmp_path / "empty")


def _write_images(d, cams, size=None) -> None:
    d.mkdir(parents=True, exist_ok=True)
    for c in cams:
        w, h = size or (c.width, c.height)
        Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(d / c.name)


def test_import_colmap(tmp_path) -> None:
    cams = _cams()
    pts = np.random.default_rng(0).normal(size=(40, 3)) * 20
    colmap_io.write_model(tmp_path / "model", cams, pts)
    _write_images(tmp_path / "imgs", cams)
    ws = scene_io.import_colmap(tmp_path / "model", tmp_path / "imgs", tmp_path / "ws")
    assert sorted(p.name for p in ws.images_dir.iterdir()) == sorted(c.name for c in cams)
    g = GeoFrame.load(ws.geo_json)
    assert g.epsg is None and g.aoi[0] < pts[:, 0].min() + 20


def test_import_colmap_bad_images(tmp_path) -> None:
    cams = _cams()
    colmap_io.write_model(tmp_path / "model", cams)
    _write_images(tmp_path / "imgs", cams[:2])
    with pytest.raises(InputError, match=r"v2\.png"):
        scene_io.import_colmap(tmp_path / "model", tmp_path / "imgs", tmp_path / "ws")
    _write_images(tmp_path / "imgs2", cams, size=(65, 48))
    with pytest.raises(InputError, match="65x48"):
        scene_io.import_colmap(tmp_path / "model", tmp_path / "imgs2", tmp_path / "ws2")
    assert not Workspace(tmp_path / "ws2").exists()


def test_skyfall_round_trip(tmp_path) -> None:
    scene = tmp_path / "scene"
    train, test = _cams(3), _cams(5)[3:]
    for c in test:
        c.name = "t" + c.name
    _write_images(scene / "images", train + test)
    scene_io.write_transforms(scene / "transforms_train.json", train)
    scene_io.write_transforms(scene / "transforms_test.json", test)
    (scene / "points3D.txt").write_text(
        "# comment\n1 0.5 1.5 2.5 10 20 30 0.1 1 2\n2 -1 -2 -3 1 2 3 0.2\n")
    ws = scene_io.import_skyfall(scene, tmp_path / "ws")
    out = tmp_path / "out"
    scene_io.export_transforms(ws, out)
    for name, cams in (("transforms_train.json", train), ("transforms_test.json", test)):
        back = scene_io.read_transforms(out / name, need_images=False)
        ref = {c.name: c for c in cams}
        assert sorted(ref) == sorted(c.name for c, _ in back)
        for c, _ in back:
            r = ref[c.name]
            assert np.abs(c.R - r.R).max() < 1e-12 and np.abs(c.t - r.t).max() < 1e-9
            assert np.allclose(c.K, r.K)
    _, pts, _ = colmap_io.read_model(ws.sparse_dir)
    assert len(pts) == 2


@pytest.mark.parametrize("content, match", [
    ("{", "not valid JSON"),
    ('{"frames": 3}', "frames"),
    ('{"frames": [{"file_path": "images/v0.png"}]}', "transform_matrix"),
    ('{"frames": [{"file_path": "images/zz.png"}]}', "zz.png"),
])
def test_bad_transforms(tmp_path, content: str, match: str) -> None:
    scene = tmp_path / "scene"
    _write_images(scene / "images", _cams(1))
    (scene / "transforms_train.json").write_text(content)
    with pytest.raises(InputError, match=match):
        scene_io.import_skyfall(scene, tmp_path / "ws")
    assert not (tmp_path / "ws" / "sparse").exists()


def test_bad_points_txt(tmp_path) -> None:
    p = tmp_path / "points3D.txt"
    p.write_text("1 0 0 x 1 2 3\n")
    with pytest.raises(InputError, match="line 1"):
        scene_io.read_points3d_txt(p)
