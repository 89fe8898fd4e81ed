"""The ``folder`` dataset: the example of docs/datasets.md, built from the real redkitchen data exactly
as the page lists it (fragments 0 and 1 as kitchen_a.ply and kitchen_b.ply; frames 0, 49, 50, 99; the
page's pairs.csv and cameras JSON files), plus other options and bad input (a synthesised
kitchen_c.npz = fragment 2 with marker "pixel features": column 0 = the point's index)."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from coff.data.benchmark import overlap_ratio, read_gt_log
from coff.data.cameras import CameraError
from coff.data.datasets import FolderDataset
from coff.data.datasets.folder import PairsFileError
from coff.data.io import PointCloudError
from coff.registry import build

DOC = Path(__file__).resolve().parents[3] / "docs" / "datasets.md"


def doc_csv() -> str:
    blocks = re.findall(r"```csv\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) == 1, "docs/datasets.md should hold one csv block"
    return blocks[0]


def doc_cameras() -> dict[str, str]:
    """{fragment name: JSON text} of the page's "`cameras/<name>.json`:" blocks."""
    return dict(re.findall(r"`cameras/(\w+)\.json`:\n\n```json\n(.*?)```", DOC.read_text(), flags=re.S))


def write_ply(path: Path, points: np.ndarray) -> None:
    import open3d as o3d

    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64))))


@pytest.fixture(scope="module")
def redkitchen(shared_path):
    return shared_path("data", "redkitchen_fragments")


@pytest.fixture(scope="module")
def example(redkitchen, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("my_scans")
    (root / "fragments").mkdir()
    (root / "cameras").mkdir()
    (root / "images").mkdir()
    xyz = [np.load(redkitchen / "fragments" / f"cloud_bin_{k}.npz")["xyz"] for k in range(3)]
    write_ply(root / "fragments" / "kitchen_a.ply", xyz[0])
    write_ply(root / "fragments" / "kitchen_b.ply", xyz[1])
    feats = np.arange(len(xyz[2]), dtype=np.float32)[:, None].repeat(2, axis=1)
    np.savez(root / "fragments" / "kitchen_c.npz", xyz=xyz[2], img_feats=feats)
    (root / "pairs.csv").write_text(doc_csv())
    cameras = doc_cameras()
    assert sorted(cameras) == ["kitchen_a", "kitchen_b"]
    for fragment, text in cameras.items():
        (root / "cameras" / f"{fragment}.json").write_text(text)
        for name in re.findall(r'"\.\./images/([^"]+)"', text):
            shutil.copy(redkitchen / "images" / name, root / "images" / name)
    return root


def test_the_documented_example_loads(example, redkitchen):
    dataset = build("dataset", {"name": "folder", "root": str(example), "views": False})
    assert len(dataset) == 2
    first, second = dataset[0], dataset[1]
    assert (first.ref_id, first.src_id, first.overlap) == ("kitchen_a", "kitchen_b", 0.8)
    assert (second.ref_id, second.src_id) == ("kitchen_b", "kitchen_a.ply")
    assert second.transform is None and second.overlap is None
    official = read_gt_log(redkitchen / "benchmarks" / "3DMatch" / "gt.log")[0].matrix
    assert np.allclose(first.transform, official, atol=1e-8)
    assert abs(overlap_ratio(first.ref_points, first.src_points, first.transform) - 0.8017) < 0.03
    assert first.ref_points.dtype == np.float32 and first.ref_views is None


def test_documented_views_match_the_depth(example):
    item = build("dataset", {"name": "folder", "root": str(example), "views": True})[0]
    for points, views, first in ((item.ref_points, item.ref_views, 0), (item.src_points, item.src_views, 50)):
        assert len(views) == 2 and views.first_view_is_fragment_frame and views.frame_ids == [0, 1]
        assert views.cameras[0].color_path.resolve() == (example / "images" / f"frame-{first:06d}.color.jpg").resolve()
        for view in range(2):  # the page's poses are right: the points agree with each view's depth
            cam = views.to_camera(points, view)
            u = np.round(cam[:, 0] * 585 / cam[:, 2] + 320).astype(int)
            v = np.round(cam[:, 1] * 585 / cam[:, 2] + 240).astype(int)
            inside = (cam[:, 2] > 0) & (u >= 0) & (u < 640) & (v >= 0) & (v < 480)
            depth = views.cameras[view].read_depth()[v[inside], u[inside]]
            assert np.mean(np.abs(depth - cam[inside, 2]) < 0.03) > 0.35, (first, view)
    (example / "cameras" / "kitchen_b.json").rename(example / "kitchen_b.json")
    try:
        with pytest.raises(CameraError, match=r"cameras/kitchen_b\.json: cameras of fragment kitchen_b\.ply not found"):
            FolderDataset(example, views=True)[0]
    finally:
        (example / "kitchen_b.json").rename(example / "cameras" / "kitchen_b.json")


def test_options_pixel_features_voxels_crop_and_augmentation(example, tmp_path):
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("ref,src\nkitchen_c,kitchen_c\n")
    full = np.load(example / "fragments" / "kitchen_c.npz")["xyz"]
    with_feats = FolderDataset(example, pairs=str(pairs), pixel_features=True, point_limit=1000)[0]
    rows = with_feats.ref_pixel_feats[:, 0].astype(int)
    assert with_feats.ref_points.shape == (1000, 3) and np.array_equal(full[rows], with_feats.ref_points)
    with pytest.raises(PointCloudError, match=r"kitchen_a\.ply: holds no pixel features"):
        FolderDataset(example, pixel_features=True)[0]
    coarse = FolderDataset(example, voxel_size=0.05)[0]
    assert len(coarse.ref_points) < 0.5 * len(FolderDataset(example)[0].ref_points)
    with pytest.raises(ValueError, match="voxel_size and pixel_features exclude each other"):
        FolderDataset(example, voxel_size=0.05, pixel_features=True)
    with pytest.raises(PairsFileError, match=r"pairs\.csv:4: training augmentation needs every pair's ground truth"):
        FolderDataset(example, augment=True)
    one = tmp_path / "one.csv"
    one.write_text("\n".join(doc_csv().splitlines()[:3]) + "\n")
    item = FolderDataset(example, pairs=str(one), augment=True)[0]
    plain = FolderDataset(example, pairs=str(one))[0]
    assert item.augmentation is not None
    assert abs(overlap_ratio(item.ref_points, item.src_points, item.transform)
               - overlap_ratio(plain.ref_points, plain.src_points, plain.transform)) < 0.02


def test_bad_pairs_files_and_fragments_name_the_file(example, tmp_path):
    def pairs(text):
        path = tmp_path / "pairs.csv"
        path.write_text(text)
        return str(path)

    with pytest.raises(PointCloudError, match=r"pairs\.csv:2: fragment 'kitchen_z' not found in .*fragments"):
        FolderDataset(example, pairs=pairs("ref,src\nkitchen_a,kitchen_z\n"))
    with pytest.raises(PairsFileError, match=r"pairs\.csv:1: the first row must be a header naming the columns 'ref' and 'src'"):
        FolderDataset(example, pairs=pairs("kitchen_a,kitchen_b\n"))
    with pytest.raises(PairsFileError, match=r"pairs\.csv:1: unknown columns \[\] or an incomplete transform"):
        FolderDataset(example, pairs=pairs("ref,src,t00,t01\nkitchen_a,kitchen_b,1,0\n"))
    header = "ref,src," + ",".join(f"t{r}{c}" for r in range(4) for c in range(4))
    with pytest.raises(PairsFileError, match=r"pairs\.csv:2: a transform needs all 16 values"):
        FolderDataset(example, pairs=pairs(f"{header}\nkitchen_a,kitchen_b,1,0,0,0" + "," * 12 + "\n"))
    with pytest.raises(PairsFileError, match=r"pairs\.csv:2: the transform must be finite with last row 0 0 0 1"):
        FolderDataset(example, pairs=pairs(f"{header}\nkitchen_a,kitchen_b," + ",".join(["1"] * 16) + "\n"))
    with pytest.raises(PairsFileError, match=r"pairs\.csv: pairs file not found"):
        FolderDataset(example, pairs=str(tmp_path / "none" / "pairs.csv"))
    mm = tmp_path / "mm"
    shutil.copytree(example, mm)
    write_ply(mm / "fragments" / "kitchen_b.ply", np.load(mm / "fragments" / "kitchen_c.npz")["xyz"] * 1000)
    with pytest.raises(PointCloudError, match=r"kitchen_b\.ply: the cloud is .* m across .* look like millimetres"):
        FolderDataset(mm)[0]
    np.save(mm / "fragments" / "kitchen_a.npy", np.zeros((5, 3)))
    with pytest.raises(PointCloudError, match=r"fragment 'kitchen_a' is ambiguous: \['kitchen_a.ply', 'kitchen_a.npy'\]"):
        FolderDataset(mm)
