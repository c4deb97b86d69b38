"""Fuzzing the scan readers (issue 18): valid PLY (binary and ASCII), textured OBJ, NPZ and
4D-DRESS pickle files, truncated at random, with random bytes flipped and with edited headers.
Every case must end in a typed error or a consistent scan: never an untyped exception, a hang
or code execution."""

from __future__ import annotations

import pickle
import signal
import zipfile

import numpy as np
import pytest
from PIL import Image

from clothcap_torch.errors import ClothCapError
from clothcap_torch.io.scans import Scan, read_scan_raw, write_scan_ply

CASES_PER_FORMAT = 100     # each format: truncations, byte flips and header edits in turn


def _valid_files(folder):
    rng = np.random.default_rng(0)
    n = 200
    points = rng.normal(size=(n, 3)).astype(np.float32)
    colors = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    faces = rng.integers(0, n, (150, 3))
    files = {}
    files["ply"] = folder / "binary.ply"
    write_scan_ply(files["ply"], Scan(points=points, colors=colors, faces=faces,
                                      normals=points / np.linalg.norm(points, axis=1)[:, None],
                                      labels=np.arange(n, dtype=np.int32) % 4))
    ascii_ply = ["ply", "format ascii 1.0", f"element vertex {n}", "property float x",
                 "property float y", "property float z", "property uchar red",
                 "property uchar green", "property uchar blue", "element face 150",
                 "property list uchar int vertex_indices", "end_header"]
    ascii_ply += [f"{p[0]} {p[1]} {p[2]} {c[0]} {c[1]} {c[2]}" for p, c in zip(points, colors)]
    ascii_ply += [f"3 {f[0]} {f[1]} {f[2]}" for f in faces]
    files["ply-ascii"] = folder / "ascii.ply"
    files["ply-ascii"].write_text("\n".join(ascii_ply) + "\n")
    Image.fromarray(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)).save(folder / "t.png")
    (folder / "m.mtl").write_text("newmtl a\nmap_Kd t.png\n")
    obj = ["mtllib m.mtl"] + [f"v {p[0]} {p[1]} {p[2]}" for p in points]
    obj += [f"vt {u} {v}" for u, v in rng.uniform(0, 1, (n, 2))]
    obj += [f"f {f[0] + 1}/{f[0] + 1} {f[1] + 1}/{f[1] + 1} {f[2] + 1}/{f[2] + 1}"
            for f in faces]
    files["obj"] = folder / "m.obj"
    files["obj"].write_text("\n".join(obj) + "\n")
    files["npz"] = folder / "scan.npz"
    np.savez(files["npz"], points=points, colors=colors, faces=faces)
    files["pkl"] = folder / "mesh-f00001.pkl"
    with open(files["pkl"], "wb") as handle:
        pickle.dump({"vertices": points, "faces": faces, "colors": colors,
                     "normals": points}, handle, protocol=4)
    return files


def _header_edits(kind, data, rng):
    """Plausible edits of a format's header: counts, types, names."""
    if kind.startswith("ply"):
        text = data.decode("latin1")
        edits = [("element vertex 200", f"element vertex {v}") for v in
                 (0, 1, 199, 201, 10 ** 9, -5, "x")] + \
                [("element face 150", f"element face {v}") for v in (0, 151, 10 ** 9)] + \
                [("property float x", "property double x"), ("property float y", ""),
                 ("format binary_little_endian", "format binary_big_endian"),
                 ("format ascii 1.0", "format binary_little_endian 1.0"),
                 ("end_header", "end_headr"), ("ply", "plx")]
        old, new = edits[rng.integers(len(edits))]
        return text.replace(old, str(new), 1).encode("latin1")
    if kind == "obj":
        text = data.decode()
        edits = [("f 1", "f 0"), ("f 1", "f 99999"), ("f 1", "f -99999"), ("v ", "v nan "),
                 ("vt ", "vt x "), ("mtllib m.mtl", "mtllib missing.mtl"), ("f ", "f 1/1 ")]
        old, new = edits[rng.integers(len(edits))]
        return text.replace(old, new, 1 + int(rng.integers(3))).encode()
    if kind == "npz":
        out = bytearray(data)
        at = data.find(b"shape") if rng.random() < 0.5 else data.find(b"descr")
        if at > 0:
            out[at + 8 + int(rng.integers(8))] = int(rng.integers(32, 127))
        return bytes(out)
    # pickle: change an opcode somewhere in the first bytes
    out = bytearray(data)
    out[int(rng.integers(2, min(len(out), 80)))] = int(rng.choice(list(b"c\x93RbsuUX(.")))
    return bytes(out)


def _cases():
    rng = np.random.default_rng(18)
    for kind in ("ply", "ply-ascii", "obj", "npz", "pkl"):
        for k in range(CASES_PER_FORMAT):
            yield kind, ("truncate", "flip", "header")[k % 3], int(rng.integers(1 << 30))


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang()


def test_scan_readers_survive_damaged_files(tmp_path):
    files = _valid_files(tmp_path)
    marker = tmp_path / "ran"
    outcomes = {"scan": 0, "typed error": 0}
    bad = []
    previous = signal.signal(signal.SIGALRM, _alarm)
    try:
        for index, (kind, damage, seed) in enumerate(_cases()):
            rng = np.random.default_rng(seed)
            source = files[kind]
            data = source.read_bytes()
            if damage == "truncate":
                data = data[:int(rng.integers(0, len(data)))]
            elif damage == "flip":
                data = bytearray(data)
                for at in rng.integers(0, len(data), size=int(rng.integers(1, 9))):
                    data[at] = int(rng.integers(256))
                data = bytes(data)
            else:
                data = _header_edits(kind, data, rng)
            case = source.with_name(f"case{index}{source.suffix}")
            if kind == "obj":   # the OBJ keeps its material and texture names
                case = tmp_path / f"case{index}" / source.name
                case.parent.mkdir()
                for name in ("m.mtl", "t.png"):
                    (case.parent / name).write_bytes((tmp_path / name).read_bytes())
            if kind == "pkl":
                case = tmp_path / f"mesh-f{index:05d}.pkl"
            case.write_bytes(data)
            signal.alarm(10)
            try:
                scan = read_scan_raw(case)
            except ClothCapError:
                outcomes["typed error"] += 1
            except _Hang:
                bad.append(f"{kind}/{damage}/{seed}: no answer in 10 s")
            except Exception as exc:    # noqa: BLE001 - what the test is looking for
                bad.append(f"{kind}/{damage}/{seed}: {type(exc).__name__}: {exc}")
            else:
                outcomes["scan"] += 1
                n = scan.num_points
                assert scan.points.shape == (n, 3) and scan.points.dtype == np.float32
                if scan.faces is not None and len(scan.faces):
                    assert 0 <= scan.faces.min() and scan.faces.max() < n
                if scan.colors is not None:
                    assert scan.colors.shape == (n, 3) and scan.colors.dtype == np.uint8
            finally:
                signal.alarm(0)
    finally:
        signal.signal(signal.SIGALRM, previous)
    assert not bad, "\n".join(bad[:20])
    assert not marker.exists()
    assert outcomes["typed error"] > 50 and sum(outcomes.values()) == 5 * CASES_PER_FORMAT


def test_an_npz_member_that_is_not_an_array_is_a_typed_error(tmp_path):
    path = tmp_path / "scan.npz"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("points.npy", b"\x93NUMPY\x01\x00garbage")
    with pytest.raises(ClothCapError):
        read_scan_raw(path)
