"""Scan readers and writers: order, colours and labels survive; bad files get typed errors."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from PIL import Image

from clothcap_torch.io.scans import (Scan, ScanError, check_scan, read_scan, read_scan_raw,
                                     to_canonical, up_axis_rotation, write_scan_npz,
                                     write_scan_ply)
from clothcap_torch.io.sequence import frame_id_from_name


def _scan(n=200, faces=True, seed=0):
    rng = np.random.default_rng(seed)
    return Scan(points=rng.normal(size=(n, 3)).astype(np.float32),
                colors=rng.integers(0, 256, size=(n, 3)).astype(np.uint8),
                normals=rng.normal(size=(n, 3)).astype(np.float32),
                faces=rng.integers(0, n, size=(2 * n, 3)) if faces else None,
                labels=rng.integers(-1, 4, size=n).astype(np.int32))


@pytest.mark.parametrize("faces", [True, False])
def test_ply_round_trip_is_exact(tmp_path, faces):
    scan = _scan(faces=faces)
    write_scan_ply(tmp_path / "s.ply", scan)
    back = read_scan_raw(tmp_path / "s.ply")
    for key in ("points", "colors", "normals", "labels"):
        assert np.array_equal(getattr(back, key), getattr(scan, key)), key
    assert (back.faces is None) == (not faces)
    if faces:
        assert np.array_equal(back.faces, scan.faces)


def test_ascii_ply_is_read_in_file_order(tmp_path):
    text = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
            "0 0 0 255 0 0\n1 0 0 0 255 0\n0 1 0 0 0 255\n3 2 1 0\n")
    (tmp_path / "a.ply").write_text(text)
    scan = read_scan_raw(tmp_path / "a.ply")
    assert scan.points.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    assert scan.colors.tolist() == [[255, 0, 0], [0, 255, 0], [0, 0, 255]]
    assert scan.faces.tolist() == [[2, 1, 0]]


def test_npz_round_trip_is_exact(tmp_path):
    scan = _scan()
    write_scan_npz(tmp_path / "s.npz", scan)
    back = read_scan_raw(tmp_path / "s.npz")
    for key in ("points", "colors", "normals", "faces", "labels"):
        assert np.array_equal(getattr(back, key), getattr(scan, key)), key


def _seam_obj(folder):
    """FORMATS.md's seam case: a quad of 2 triangles, 4 positions, 6 UVs (one island per
    triangle); the top half of the texture is red, the bottom half blue."""
    img = np.zeros((8, 8, 3), np.uint8)
    img[:4, :, 0] = 255
    img[4:, :, 2] = 255
    Image.fromarray(img).save(folder / "tex.png")
    (folder / "m.mtl").write_text("newmtl mat0\nKd 1 1 1\nmap_Kd tex.png\n")
    (folder / "m.obj").write_text(
        "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
        "vt 0.1 0.9\nvt 0.9 0.9\nvt 0.9 0.6\nvt 0.1 0.1\nvt 0.9 0.1\nvt 0.9 0.4\n"
        "usemtl mat0\nf 1/1 2/2 3/3\nf 1/4 3/5 4/6\n")
    return folder / "m.obj"


def test_obj_seam_keeps_vertex_order_and_averages_corner_colours(tmp_path):
    scan = read_scan_raw(_seam_obj(tmp_path))
    assert scan.points.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    assert scan.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    red, blue = np.array([255, 0, 0]), np.array([0, 0, 255])
    assert np.array_equal(scan.colors[1], red)          # only in the red island
    assert np.array_equal(scan.colors[3], blue)         # only in the blue island
    for seam in (0, 2):                                 # in both: the average
        assert np.abs(scan.colors[seam].astype(int) - (red + blue) / 2).max() <= 1


def test_obj_polygons_and_negative_indices(tmp_path):
    (tmp_path / "q.obj").write_text("v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 1 1 0 0 0 1\n"
                                    "v 0 1 0 1 1 1\nf -4 -3 -2 -1\n")
    scan = read_scan_raw(tmp_path / "q.obj")
    assert scan.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert scan.colors.tolist() == [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]]


def test_4ddress_pickle_with_and_without_colours(tmp_path):
    take = tmp_path / "Meshes_pkl"
    take.mkdir()
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    with open(take / "mesh-f00011.pkl", "wb") as handle:
        pickle.dump({"vertices": verts, "faces": np.array([[0, 1, 2]]),
                     "colors": np.array([[10, 20, 30, 255]] * 3, np.uint8),
                     "normals": np.zeros((3, 3)), "uvs": np.zeros((3, 2))}, handle)
    scan = read_scan_raw(take / "mesh-f00011.pkl")
    assert scan.colors.tolist() == [[10, 20, 30]] * 3 and scan.faces.tolist() == [[0, 1, 2]]
    # no colours: sample the atlas, stored bottom-up (row 0 is v = 0)
    atlas = np.zeros((8, 8, 3), np.uint8)
    atlas[:4, :, 1] = 255  # rows 0-3 = bottom half (v < 0.5) green
    atlas[4:, :, 0] = 255  # top half red
    with open(take / "atlas-f00012.pkl", "wb") as handle:
        pickle.dump(atlas, handle)
    with open(take / "mesh-f00012.pkl", "wb") as handle:
        pickle.dump({"vertices": verts, "faces": np.array([[0, 1, 2]]),
                     "uvs": np.array([[0.5, 0.1], [0.5, 0.9], [0.5, 0.1]])}, handle)
    scan = read_scan_raw(take / "mesh-f00012.pkl")
    assert scan.colors.tolist() == [[0, 255, 0], [255, 0, 0], [0, 255, 0]]


def test_units_and_up_axis_conversion():
    raw = Scan(points=np.array([[1000.0, 2000.0, 1700.0]], np.float32))
    scan = to_canonical(raw, "mm", "+z")
    assert np.allclose(scan.points, [[1.0, 1.7, -2.0]])  # (x, y, z) -> (x, z, -y)
    for axis in ("+x", "-x", "+y", "-y", "+z", "-z"):
        R = up_axis_rotation(axis)
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        up = np.zeros(3)
        up["xyz".index(axis[1])] = 1.0 if axis[0] == "+" else -1.0
        assert np.allclose(R @ up, [0, 1, 0])


def test_mm_data_declared_as_metres_is_refused(tmp_path):
    scan = Scan(points=np.array([[0, 0, 0], [0, 1750, 0]], np.float32))
    write_scan_ply(tmp_path / "mm.ply", scan)
    with pytest.raises(ScanError) as err:
        read_scan(tmp_path / "mm.ply", units="m")
    assert "declare units 'mm'" in str(err.value)
    assert read_scan(tmp_path / "mm.ply", units="mm").points[1, 1] == pytest.approx(1.75)


def test_empty_nan_truncated_missing_scans(tmp_path):
    with pytest.raises(ScanError, match="empty"):
        check_scan(Scan(points=np.zeros((0, 3), np.float32)))
    with pytest.raises(ScanError, match="NaN"):
        check_scan(Scan(points=np.array([[0, np.nan, 0]], np.float32)))
    write_scan_ply(tmp_path / "ok.ply", _scan())
    data = (tmp_path / "ok.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) // 2])
    with pytest.raises(ScanError, match="could not be read"):
        read_scan_raw(tmp_path / "cut.ply")
    with pytest.raises(ScanError, match="does not exist"):
        read_scan_raw(tmp_path / "missing.ply")


@pytest.mark.parametrize("name, frame", [("shortlong_hips.000001.ply", 1),
                                         ("mesh-f00011.pkl", 11), ("Frame000042.obj", 42),
                                         ("000123.npz", 123), ("take2_frame_0007.ply", 7)])
def test_frame_ids_from_file_names(name, frame):
    assert frame_id_from_name(name) == frame
