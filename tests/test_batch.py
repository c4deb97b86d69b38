"""The pipeline as a batch job: ``clothcap run``, its manifest, resume after SIGKILL, a corrupt
frame, the output lock, bad input, plans and a real Slurm array, and ``clothcap report`` in
headless Chromium."""

from __future__ import annotations

import base64
import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from clothcap_torch import batch, timing
from clothcap_torch.cli import main
from clothcap_torch.config import SynthConfig
from clothcap_torch.errors import ClothCapError
from clothcap_torch.io import writer
from clothcap_torch.io.schema import validate
from clothcap_torch.io.writer import OutputError, OutputLockedError, output_lock, write_json
from clothcap_torch.pipeline import run
from clothcap_torch.synth import synthesize

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "clothcap_torch.cli"]


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    """Three tiny synthetic sequences: ``{name: (folder, garment configuration)}``."""
    root = tmp_path_factory.mktemp("batch")
    specs = {"a": ("tshirt_longpants", 3, 1), "b": ("tshirt_shorts", 2, 2),
             "c": ("tshirt_longpants", 2, 3)}
    out = {}
    for name, (garments, frames, seed) in specs.items():
        synthesize(root / name, SynthConfig(garments=garments, frames=frames, points=6000,
                                            seed=seed))
        out[name] = (root / name, garments)
    return out


#: The orchestration tests run the paper's A-pose stage 1 (their sequences start in an A-pose):
#: it halves their time. The any-pose stage 1 is tested in test_align and test_robust_pose.
A_POSE = ("--set", "align.any_pose=false")


@pytest.fixture(scope="module")
def finished(sequences, tmp_path_factory):
    """Sequence b run once through every stage by the CLI (a subprocess, one thread): its
    output folder, which the tests that write copy first, and the last line it printed. The
    tests that use it share one xdist worker (``xdist_group``), so it runs once."""
    seq, garments = sequences["b"]
    out = tmp_path_factory.mktemp("finished") / "out"
    done = _cli("run", str(seq), "--garments", garments, "--out", str(out), "--threads", "1",
                *A_POSE)
    assert done.returncode == 0, done.stderr[-2000:]
    return out, json.loads(done.stdout.strip().splitlines()[-1])


def _copy(finished, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(finished[0], out)
    return out


def _cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=timeout)


def _outputs(out: Path) -> dict[str, object]:
    """Every output file of a run but the manifests and energy logs (they hold timings) and the
    lock: npz files as their arrays, the rest as bytes."""
    files = {}
    for path in sorted(out.rglob("*")):
        rel = path.relative_to(out).as_posix()
        if path.is_dir() or path.name in ("run.json", writer.LOCK_NAME) \
                or rel.endswith("_energies.json"):
            continue
        if path.suffix == ".npz":
            with np.load(path) as data:
                files[rel] = {k: data[k] for k in data}
        else:
            files[rel] = path.read_bytes()
    return files


def _run(seq: Path, garments: str, out: Path, *extra: str) -> int:
    """``clothcap run`` in this process, one thread."""
    return main(["run", str(seq), "--garments", garments, "--out", str(out), "--threads", "1",
                 *A_POSE, *extra])


def _same(a: dict[str, object], b: dict[str, object]) -> list[str]:
    differ = sorted(set(a) ^ set(b))
    for key in set(a) & set(b):
        x, y = a[key], b[key]
        if isinstance(x, dict):
            if x.keys() != y.keys() or any(not np.array_equal(x[k], y[k]) for k in x):
                differ.append(key)
        elif x != y:
            differ.append(key)
    return differ


@pytest.mark.xdist_group("finished")
def test_run_chains_every_stage_into_one_manifest_and_a_rerun_skips(sequences, finished,
                                                                     tmp_path, capsys):
    seq, garments = sequences["b"]
    out = _copy(finished, tmp_path)
    printed = finished[1]
    assert printed["failed"] == [] and [s["stage"] for s in printed["stages"]] == \
        ["align", "segment", "track_garments", "undress"]
    doc = json.loads((out / "run.json").read_text())
    validate(doc, "run", "run.json")
    assert doc["stages"] == ["align", "segment", "track_garments", "undress"]
    assert doc["input"]["garments"] == garments
    assert [f["status"] for f in doc["frames"]] == ["done", "done"]
    for frame in doc["frames"]:
        assert frame["stage"] == "undress" and frame["seconds"] > 0
        # where the seconds went, summed over the stages: the parts add up to the whole
        assert frame["timing"]["optimisation"] > 0 and frame["timing"]["writing"] > 0
        assert frame["timing"]["correspondences"] > 0
        assert sum(frame["timing"].values()) == pytest.approx(frame["seconds"], abs=0.01)
        assert frame["metrics"]["align.scan_to_mesh_mean_mm"] < 5
        assert frame["metrics"]["track_garments.tshirt__scan_to_mesh_mean_mm"] < 5
        assert frame["metrics"]["undress.outside_cloth_share"] < 0.05
        assert "segment.confidence" in frame["metrics"]
    for stage in doc["pipeline"]["stages"]:
        assert stage["done"] == 2 and stage["frames_per_second"] > 0
        assert (out / stage["manifest"]).is_file()
    assert "track_garments.part_mesh" in doc["artifacts"]
    assert doc["quality"] == {"flagged": []} and not any("flags" in f for f in doc["frames"])
    assert (out / "garments" / "frames" / "frame_000001_tshirt.ply").is_file()
    before = _outputs(out)
    assert _run(seq, garments, out) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert all(s["done"] == 0 and s["skipped"] == 2 for s in again["stages"])
    assert _same(before, _outputs(out)) == []


@pytest.mark.xdist_group("finished")
def test_a_run_killed_mid_frame_resumes_to_the_outputs_of_an_uninterrupted_run(sequences,
                                                                                finished,
                                                                                tmp_path):
    seq, garments = sequences["b"]
    args = [str(seq), "--garments", garments, "--threads", "1", *A_POSE]
    killed = tmp_path / "killed"
    proc = subprocess.Popen(CLI + ["run", *args, "--out", str(killed)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    marker = killed / "garments" / "frames" / "frame_000000.npz"   # in the last stage
    end = time.monotonic() + 300
    while not marker.exists() and proc.poll() is None and time.monotonic() < end:
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    doc = json.loads((killed / "garments" / "run.json").read_text())
    assert [f["status"] for f in doc["frames"]].count("done") < 2     # it did stop mid-stage
    for name in ("run.json",):     # what is there under its final name is complete
        for path in killed.rglob(name):
            json.loads(path.read_text())

    resumed = _cli("run", *args, "--out", str(killed))
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    record = json.loads(resumed.stdout.strip().splitlines()[-1])
    assert record["stages"][0]["skipped"] == 2                        # align was not redone
    assert not list(killed.rglob("*.tmp"))       # the killed run's temporaries are gone
    assert _same(_outputs(finished[0]), _outputs(killed)) == []


def test_a_corrupt_frame_is_recorded_as_failed_and_the_run_goes_on(sequences, tmp_path,
                                                                    capsys, caplog):
    seq, garments = sequences["a"]
    copy = tmp_path / "seq"
    shutil.copytree(seq, copy)
    frames = json.loads((copy / "sequence.json").read_text())["frames"]
    broken = copy / frames[1]["scan"]["path"]
    broken.write_bytes(broken.read_bytes()[:200])
    out = tmp_path / "out"
    assert _run(copy, garments, out) == 3
    doc = json.loads((out / "run.json").read_text())
    status = {f["frame_id"]: f for f in doc["frames"]}
    assert status[1]["status"] == "failed" and status[1]["stage"] == "align"
    assert broken.name in status[1]["error"]
    assert status[0]["status"] == status[2]["status"] == "done"
    assert (out / "garments" / "frames" / "frame_000002.npz").is_file()
    assert "frame 1 failed in align" in caplog.text
    assert doc["quality"]["flagged"] == [1] and status[1]["flags"][0]["flag"] == "failed"
    assert "quality: 1 of 3 frames flagged" in capsys.readouterr().err

    assert main(["run", str(copy), "--garments", garments, "--out", str(out), *A_POSE,
                 "--fail-fast", "--force"]) == 2
    assert "frame_000001" in capsys.readouterr().err


def test_a_second_writer_of_the_same_output_is_refused(sequences, tmp_path):
    seq, garments = sequences["b"]
    out = tmp_path / "out"
    write_json(out / "earlier.json", {"kept": True})
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom clothcap_torch.io.writer import "
         "output_lock\nwith output_lock(sys.argv[1]):\n    print('held', flush=True)\n"
         "    time.sleep(60)\n", str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(OutputLockedError, match=f"held by .*{holder.pid}"):
            run(seq, garments, out)
    finally:
        holder.kill()
        holder.wait()
    assert json.loads((out / "earlier.json").read_text()) == {"kept": True}
    assert not (out / "alignment").exists()
    assert (out / ".clothcap.lock").is_file()   # a killed holder leaves its file behind
    with output_lock(out):                 # freed by the kernel when its holder died
        with output_lock(out):             # and nested use in one process is fine
            pass
        assert (out / ".clothcap.lock").is_file()   # still held by the outer block
    assert not (out / ".clothcap.lock").exists()    # a clean exit leaves no lock file


@pytest.mark.xdist_group("finished")
def test_bad_input_gets_one_clear_line(sequences, finished, tmp_path, capsys):
    seq, garments = sequences["b"]
    out = tmp_path / "fresh"
    cases = [
        (["run", str(seq), "--garments", "ballgown", "--out", str(out)],
         "unknown garment configuration 'ballgown'"),
        (["run", str(tmp_path / "nowhere"), "--garments", garments, "--out", str(out)],
         "nowhere"),
        (["run", str(seq), "--out", str(out)], "no --garments"),
        (["run", "--plan", str(tmp_path / "plan.json")], "no plan"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Fix:" in err and err.count("\n") == 1, err
    assert not out.exists() or not any(out.rglob("*.npz"))

    out = _copy(finished, tmp_path)                  # a finished run of the sequence
    before = _outputs(out)
    assert main(["run", str(seq), "--garments", garments, "--out", str(out), *A_POSE,
                 "--set", "multi_cloth.w_data=500"]) == 2
    err = capsys.readouterr().err
    assert "belongs to another run" in err and "multi_cloth.w_data: 1000" in err
    assert "--force" in err
    assert main(["run", str(seq), "--garments", "tshirt_longpants", "--out", str(out),
                 *A_POSE]) == 2
    assert "garments tshirt_shorts -> tshirt_longpants" in capsys.readouterr().err
    assert main(["track-garments", str(out), "--set", "multi_cloth.w_boundary=1"]) == 2
    assert "multi_cloth.w_boundary" in capsys.readouterr().err
    assert _same(before, _outputs(out)) == []         # nothing of the run was touched


def test_output_errors_name_the_cause_and_keep_the_earlier_file(tmp_path, monkeypatch):
    target = tmp_path / "run.json"
    write_json(target, {"frames": 1})
    for code, reason in ((errno.ENOSPC, "the disk is full"),
                         (errno.EROFS, "the file system is read-only")):
        def refuse(src, dst, code=code):
            raise OSError(code, os.strerror(code))
        monkeypatch.setattr(writer.os, "replace", refuse)
        with pytest.raises(OutputError, match=reason):
            write_json(target, {"frames": 2})
        monkeypatch.undo()
        assert json.loads(target.read_text()) == {"frames": 1}
        assert not list(tmp_path.glob("*.tmp"))


def test_plan_reads_a_manifest_and_the_array_index_picks_an_entry(sequences, tmp_path,
                                                                   monkeypatch, capsys):
    (tmp_path / "list").mkdir()
    manifest = tmp_path / "list" / "manifest.txt"
    rel = os.path.relpath(sequences["b"][0], manifest.parent)
    manifest.write_text(f"# sequences\n{sequences['a'][0]} tshirt_longpants\n\n"
                        f"{rel}   # default garments\n{sequences['c'][0]} tshirt_longpants c2\n")
    root = tmp_path / "root"
    assert main(["plan", str(manifest), "--out", str(root), "--garments", "tshirt_shorts"]) == 0
    capsys.readouterr()
    entries = batch.load_plan(root / "plan.json")
    assert [(e.name, e.garments) for e in entries] == [
        ("a", "tshirt_longpants"), ("b", "tshirt_shorts"), ("c2", "tshirt_longpants")]
    assert entries[1].scan_dir == sequences["b"][0].resolve()
    assert entries[2].out == (root / "c2").resolve()
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "2")
    assert batch.plan_entry(root / "plan.json", None).name == "c2"
    assert main(["run", "--plan", str(root / "plan.json"), "--array-index", "3"]) == 2
    assert "array index 3 is out of range; expected 0..2" in capsys.readouterr().err

    manifest.write_text(f"{sequences['a'][0]} tshirt_longpants\n{sequences['a'][0]}\n")
    with pytest.raises(batch.PlanError, match="also that of line 1"):
        batch.read_manifest(manifest, root, "tshirt_shorts")
    manifest.write_text(f"{sequences['a'][0]}\n")
    with pytest.raises(batch.PlanError, match="no garment configuration"):
        batch.read_manifest(manifest, root)
    manifest.write_text(f"{tmp_path / 'missing'} tshirt_shorts\n")
    with pytest.raises(ClothCapError, match="manifest.txt:1: no sequence.json"):
        batch.read_manifest(manifest, root)

    (tmp_path / "list" / "ok.txt").write_text(f"{sequences['b'][0]} tshirt_shorts\n")
    script, count = batch.write_sbatch(tmp_path / "list" / "ok.txt", root, partition="gpu",
                                       cpus=4, mem="8G", max_parallel=2,
                                       extra=["--set", "align.max_points=5000"])
    text = script.read_text()
    assert count == 1 and "#SBATCH --array=0-0%2" in text and "--partition=gpu" in text
    assert "--cpus-per-task=4" in text and "--mem=8G" in text
    assert f"{sys.executable} -m clothcap_torch.cli run --plan" in text
    assert "--set align.max_points=5000" in text


_SLURM = shutil.which("sbatch") is not None and "SLURM_CONF" in os.environ


@pytest.mark.skipif(not _SLURM and os.environ.get("CLOTHCAP_REQUIRE_SLURM") != "1",
                    reason="no Slurm cluster (scripts/slurm_local.sh start; CI requires one)")
def test_a_slurm_array_runs_every_sequence(sequences, tmp_path, capsys):
    assert _SLURM, "CLOTHCAP_REQUIRE_SLURM=1 but no sbatch / SLURM_CONF"
    manifest = tmp_path / "manifest.txt"
    manifest.write_text("".join(f"{folder} {garments}\n"
                                for folder, garments in sequences.values()))
    root = tmp_path / "root"
    assert main(["slurm", str(manifest), "--out", str(root), "--cpus", "1", "--wait",
                 "--timeout", "900", "--set", "segment.history=4", *A_POSE]) == 0, \
        capsys.readouterr().err
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["tasks"] == 3 and report["job_id"].isdigit()
    for entry, (name, (folder, _)) in zip(report["entries"], sequences.items()):
        assert entry["name"] == name and entry["status"] == "done"
        out = Path(entry["out"])
        doc = json.loads((out / "run.json").read_text())
        frames = json.loads((folder / "sequence.json").read_text())["frames"]
        assert [f["status"] for f in doc["frames"]] == ["done"] * len(frames)
        for frame in frames:
            assert (out / "garments" / "frames" / f"frame_{frame['frame_id']:06d}.npz").is_file()
        assert doc["config"]["segment"]["history"] == 4
    logs = sorted((root / "logs").glob(f"{report['job_id']}_*.out"))
    assert len(logs) == 3


@pytest.mark.skipif(not _SLURM and os.environ.get("CLOTHCAP_REQUIRE_SLURM") != "1",
                    reason="no Slurm cluster (scripts/slurm_local.sh start; CI requires one)")
def test_a_chunked_slurm_plan_runs_the_later_chunks_after_chunk_0_then_stitches(
        sequences, tmp_path, capsys):
    """Issue 22: three chained jobs on a real Slurm: chunk 0, the later chunks once it has
    succeeded (--dependency=afterok), the stitch job after them."""
    assert _SLURM, "CLOTHCAP_REQUIRE_SLURM=1 but no sbatch / SLURM_CONF"
    seq, garments = sequences["a"]
    manifest = tmp_path / "manifest.txt"
    manifest.write_text(f"{seq} {garments}\n")
    root = tmp_path / "root"
    assert main(["slurm", str(manifest), "--out", str(root), "--cpus", "1", "--chunk", "1",
                 "--overlap", "0", "--wait", "--timeout", "900", *A_POSE]) == 0, \
        capsys.readouterr().err
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["tasks"] == 3 and len(report["jobs"]) == 3     # chunk 0, chunks 1-2, stitch
    assert [(r["chunk"], r["status"], r["stitched"]) for r in report["entries"]] == [
        (0, "done", True), (1, "done", True), (2, "done", True)]
    doc = json.loads((root / seq.name / "run.json").read_text())
    assert [f["status"] for f in doc["frames"]] == ["done"] * 3
    assert [c["first"] for c in doc["chunks"]] == [0, 1, 2]
    logs = {p.name for p in (root / "logs").iterdir()}
    assert f"{report['jobs'][0]}_0.out" in logs and f"{report['jobs'][2]}_stitch.out" in logs
    assert {f"{report['jobs'][1]}_1.out", f"{report['jobs'][1]}_2.out"} <= logs


_CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _chromium(*args: str) -> subprocess.CompletedProcess:
    # software WebGL (SwiftShader): CI machines have no GPU
    return subprocess.run([_CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu",
                           "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                           "--virtual-time-budget=20000", *args],
                          capture_output=True, text=True, timeout=180)


@pytest.mark.xdist_group("finished")
def test_the_report_shows_metrics_previews_and_the_garments_in_3d(finished, sequences, tmp_path,
                                                                   capsys):
    from PIL import Image

    out = _copy(finished, tmp_path)
    seq, garments = sequences["b"]
    assert main(["evaluate", str(out), "--truth", str(seq)]) == 0   # a synthetic sequence
    truth = json.loads((out / "metrics.json").read_text())
    capsys.readouterr()
    # frame 1's parts moved 20 cm to the side in this copy: the tiny sequence hardly moves
    # between its two frames (a pixel or less on screen), and the 3D view must be seen to draw
    # each frame's own vertices
    moved = out / "garments" / "frames" / "frame_000001.npz"
    with np.load(moved) as data:
        arrays = {k: data[k] + np.float32([0.2, 0, 0]) if k.endswith("__vertices") else data[k]
                  for k in data.files}
    np.savez(moved, **arrays)
    assert main(["report", str(out)]) == 0
    made = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    report = out / "report"
    assert made["frame"] == 1 and made["garments"] and made["gif_frames"] == 2
    page = (report / "index.html").read_text()
    assert "<td>track_garments</td><td>2</td><td>0</td>" in page
    assert f"<h1>clothcap report: {seq.name}, {garments}</h1>" in page   # not the folder "out"
    accuracy = truth["segmentation"]["summary"]["accuracy"]       # the truth's figures shown
    assert ("<tr><td>segmentation: share of points right</td>"
            f"<td>{accuracy['mean']:.3f}</td><td>{accuracy['min']:.3f}</td></tr>") in page
    p95 = truth["alignment"]["summary"]["scan_to_alignment_p95_mm"]
    assert (f"<td>single mesh: p95 scan-to-mesh (mm)</td><td>{p95['mean']:.1f}</td>"
            f"<td>{p95['max']:.1f}</td>") in page
    assert page.index("<h1>") < page.index('id="quality"') < page.index('id="truth"')
    import pygltflib

    # the page holds its GLB once (no copy beside it): both frames, animated
    assert not (report / "sequence.glb").exists() and made["glb_bytes"] > 1000
    embedded = re.search(r'src="data:model/gltf-binary;base64,([^"]+)"', page).group(1)
    gltf = pygltflib.GLTF2.load_from_bytes(base64.b64decode(embedded))
    assert 'id="download" download="sequence.glb"' in page
    assert gltf.extras["frame_ids"] == [0, 1] and len(gltf.animations) == 1
    with np.load(out / "garments" / "frames" / "frame_000001.npz") as frame, \
            np.load(out / "garments" / "template.npz") as template:
        names = [str(n) for n in template["part_names"]]
        sizes = {n: len(frame[f"{n}__vertices"]) for n in names}
    for name in names:    # a garment's vertices are its UV layout's (a seam's once per chart)
        layout = out / "undress" / "uv" / f"{name}.npz"
        if name != "skin":
            with np.load(layout) as data:
                sizes[name] = len(data["vertex"])
    assert sorted(m.name for m in gltf.meshes) == sorted(names)
    assert {m.name: gltf.accessors[m.primitives[0].attributes.POSITION].count
            for m in gltf.meshes} == sizes
    for mesh in gltf.meshes:       # the legend's colour is the 3D view's (linear in glTF)
        factor = gltf.materials[mesh.primitives[0].material].pbrMetallicRoughness.baseColorFactor
        rgb = "#%02x%02x%02x" % tuple(round(255 * c ** (1 / 2.2)) for c in factor[:3])
        assert f'style="background:{rgb}"></span>{mesh.name} ' in page, (mesh.name, rgb)
        # ... and the colours baked from the scans are its second material variant
        mappings = mesh.primitives[0].extensions["KHR_materials_variants"]["mappings"]
        scan = gltf.materials[mappings[1]["material"]].pbrMetallicRoughness
        assert (scan.baseColorTexture is not None) == (mesh.name != "skin"), mesh.name
    assert '<select id="colours">' in page
    assert Image.open(report / "sequence.gif").n_frames == 2
    for name in ("metrics.png", "preview_000000.png", "preview_000001.png"):
        assert Image.open(report / name).size[0] > 300
    assert oct((report / "index.html").stat().st_mode & 0o777) != oct(0o600)
    assert main(["report", str(out), "--frame", "7"]) == 2
    assert "frame 7 is not finished" in capsys.readouterr().err

    if not _CHROMIUM:
        if os.environ.get("CLOTHCAP_REQUIRE_CHROMIUM") == "1":
            pytest.fail("CLOTHCAP_REQUIRE_CHROMIUM=1 but no chromium on PATH")
        pytest.skip("no chromium (apt-get install chromium; CI requires it)")
    url = (report / "index.html").as_uri()
    dom = _chromium("--dump-dom", url)
    body = re.search(r"<body[^>]*>", dom.stdout)
    assert body, dom.stderr[-2000:]
    assert 'data-viewer="loaded"' in body.group(0) and 'data-errors="0"' in body.group(0), \
        body.group(0)
    # the title first, then the quality flags, then the 3D view
    assert dom.stdout.index("<h1>") < dom.stdout.index('id="quality"') < \
        dom.stdout.index("<model-viewer")
    assert "Quality: 0 of 2 frames flagged" in dom.stdout
    assert 'data-variants="part colours|scan colours"' in body.group(0), body.group(0)
    scan = re.search(r"<body[^>]*>", _chromium("--dump-dom", url + "?colours=scan").stdout)
    assert scan and 'data-variant="scan colours"' in scan.group(0), scan
    shot = tmp_path / "shot.png"
    _chromium("--window-size=900,1000", f"--screenshot={shot}", url)
    page_shot = np.asarray(Image.open(shot).convert("RGB"), dtype=float)
    background = np.array([0xF2, 0xF2, 0xF5], dtype=float)
    rows, cols = np.nonzero(np.abs(page_shot - background).sum(-1) < 3)   # the view's box
    assert len(rows), "no 3D view in the screenshot"
    view = page_shot[rows.min():rows.max() + 1, cols.min():cols.max() + 1]
    assert view.shape[0] > 400 and view.shape[1] > 500, view.shape
    drawn = np.abs(view - background).sum(-1) > 30
    assert drawn.mean() > 0.05, f"the 3D view is empty ({drawn.mean():.3f} of it drawn)"
    coloured = (view.max(-1) - view.min(-1)) > 60     # garments in their part colours
    assert coloured.mean() > 0.01
    # the view plays the sequence: its time advances, and frames 0 and 1 differ on screen
    # (up to three loads: once, in a full test run on two busy cores, the DOM was dumped at
    # time 0.000, before the viewer had drawn a frame; the test run alone, twice, it played)
    for _ in range(3):
        played = re.search(r'data-time="([0-9.]+)"',
                           _chromium("--dump-dom", url + "?play=1").stdout)
        if played and float(played.group(1)) > 0:
            break
    assert played and float(played.group(1)) > 0, "the animation did not play"
    fps = json.loads((out / "alignment" / "run.json").read_text())["fps"]
    held = re.search(r'data-time="([0-9.]+)"', _chromium("--dump-dom", url + "?frame=1").stdout)
    assert held and abs(float(held.group(1)) - 1.5 / fps) < 1e-3, "frame 1 is not held"
    masks = []
    for frame_id in (0, 1):
        _chromium("--window-size=900,1000", f"--screenshot={shot}", f"{url}?frame={frame_id}")
        still = np.asarray(Image.open(shot).convert("RGB"), dtype=float)
        masks.append(np.abs(still[rows.min():rows.max() + 1, cols.min():cols.max() + 1] -
                            background).sum(-1) > 30)
    drawn = [round(float(m.mean()), 4) for m in masks]
    changed = (masks[0] != masks[1]).mean()
    assert min(drawn) > 0.05, f"a frame's view is empty ({drawn} of it drawn)"
    assert changed > 0.02, f"frames 0 and 1 draw the same silhouette ({changed:.4f} differ, " \
        f"{drawn} drawn)"


# ----- issue 18: a full disk, changed inputs, signals, no colours ------------------------
def _mount_tmpfs(where: Path, size: int) -> bool:
    """A tmpfs of ``size`` bytes at ``where``; False where mounting is not allowed (not root,
    no CAP_SYS_ADMIN), unless CLOTHCAP_REQUIRE_TMPFS=1 (.ci/run) makes that a failure."""
    where.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          capture_output=True, text=True) if shutil.which("mount") else None
    if done is not None and done.returncode == 0:
        return True
    if os.environ.get("CLOTHCAP_REQUIRE_TMPFS") == "1":
        pytest.fail(f"cannot mount a tmpfs: {done.stderr if done else 'no mount command'}")
    return False


@pytest.mark.xdist_group("finished")
def test_a_run_on_a_disk_that_fills_up_stops_with_the_reason_and_resumes(sequences, finished,
                                                                         tmp_path):
    seq, garments = sequences["b"]
    total = sum(p.stat().st_size for p in finished[0].rglob("*") if p.is_file())
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, total // 2):
        pytest.skip("mounting a tmpfs is not allowed here")
    try:
        out = disk / "out"
        args = ["run", str(seq), "--garments", garments, "--threads", "1", *A_POSE,
                "--out", str(out)]
        full = _cli(*args)
        assert full.returncode == 2, full.stderr[-2000:]
        last = full.stderr.strip().splitlines()[-1]
        assert "the disk is full" in last and "Traceback" not in full.stderr, full.stderr
        rerun = _cli(*args)            # still full: the same clear stop, no crash
        assert rerun.returncode == 2 and "the disk is full" in rerun.stderr, rerun.stderr
        subprocess.run(["mount", "-o", f"remount,size={4 * total}", str(disk)], check=True)
        resumed = _cli(*args)
        assert resumed.returncode == 0, resumed.stderr[-2000:]
        assert not list(out.rglob("*.tmp"))
        assert _same(_outputs(finished[0]), _outputs(out)) == []
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


@pytest.mark.xdist_group("finished")
def test_a_changed_scan_is_refused_not_skipped(sequences, finished, tmp_path, capsys):
    seq, garments = sequences["b"]
    copy = tmp_path / "seq"
    shutil.copytree(seq, copy)
    out = _copy(finished, tmp_path)
    align = ["align", str(copy), "--out", str(out), "--threads", "1", *A_POSE]
    frames = json.loads((copy / "sequence.json").read_text())["frames"]
    scan = copy / frames[1]["scan"]["path"]
    os.utime(scan)                                 # touched, same bytes: still the same input
    assert main(align) == 0                        # (a copied sequence: its manifest moved)
    capsys.readouterr()
    scan.write_bytes(bytes(len(scan.read_bytes())))     # zeroed, same size
    before = _outputs(out)
    assert main(align) == 2
    err = capsys.readouterr().err
    assert "input files changed" in err and "frame 1 (scan)" in err and "--force" in err
    assert _same(before, _outputs(out)) == []


@pytest.mark.parametrize("sig, code, name", [(signal.SIGTERM, 143, "SIGTERM"),
                                             (signal.SIGINT, 130, "SIGINT")])
def test_a_signal_ends_a_run_in_one_line(sequences, tmp_path, sig, code, name):
    seq, garments = sequences["a"]
    out = tmp_path / "out"
    # (a job started in the background may inherit SIGINT ignored: the child gets it back)
    proc = subprocess.Popen(CLI + ["align", str(seq), "--out", str(out), "--threads", "1",
                                   *A_POSE], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    marker = out / "alignment" / "run.json"
    end = time.monotonic() + 120
    while not marker.exists() and proc.poll() is None and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(1.0)                           # inside stage 1
    assert proc.poll() is None
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    lines = [line for line in err.splitlines() if line.strip() and "align:" not in line]
    assert proc.returncode == code, err[-2000:]
    assert "Traceback" not in err and lines[-1].startswith(f"clothcap: stopped by {name}")
    assert "run the same command again to resume" in lines[-1]
    assert not list(out.rglob("*.tmp"))


def test_prefetch_workers_die_with_their_parent(sequences, tmp_path):
    seq, _ = sequences["a"]
    script = (
        "import multiprocessing, sys, time\n"
        "from clothcap_torch.io.dataset import ScanSequence, frame_loader\n"
        f"loader = iter(frame_loader(ScanSequence({str(seq)!r}), workers=1))\n"
        "next(loader)\n"
        "print(' '.join(str(p.pid) for p in multiprocessing.active_children()), flush=True)\n"
        "time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    workers = [int(p) for p in proc.stdout.readline().split()]
    assert workers
    proc.kill()
    proc.wait()
    end = time.monotonic() + 1.5             # torch's own watchdog takes about 5 s
    while time.monotonic() < end:
        alive = [p for p in workers if Path(f"/proc/{p}").exists() and
                 "Z" not in Path(f"/proc/{p}/stat").read_text().split()[2]]
        if not alive:
            break
        time.sleep(0.05)
    assert not alive


def test_a_scan_without_colours_fails_before_the_alignment(tmp_path, capsys):
    from clothcap_torch.io.scans import Scan, write_scan_ply
    from clothcap_torch.io.sequence import import_folder

    rng = np.random.default_rng(0)
    folder = tmp_path / "nocolour"
    folder.mkdir()
    for k in range(2):
        points = (rng.uniform(-1, 1, (3000, 3)) * [0.2, 0.85, 0.1] + [0, 0.9, 0])
        write_scan_ply(folder / f"frame_{k:06d}.ply", Scan(points=points.astype(np.float32)))
    import_folder(folder, units="m")
    out = tmp_path / "out"
    assert main(["run", str(folder), "--garments", "tshirt_longpants", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "has no colours" in err and "clothcap align" in err
    assert not (out / "alignment").exists()


def test_run_json_calls_a_frame_done_only_when_every_stage_finished_it():
    from clothcap_torch.pipeline import _frame_status

    align = {"frames": [{"frame_id": 0, "status": "done", "seconds": 1.0, "metrics": {}},
                        {"frame_id": 1, "status": "failed", "error": "lost"}]}
    segment = {"frames": [{"frame_id": 0, "status": "failed", "error": "no colours"},
                          {"frame_id": 1, "status": "pending"}]}
    frames = _frame_status({"align": align})
    assert [f["status"] for f in frames] == ["pending", "failed"]
    frames = _frame_status({"align": align, "segment": segment})
    assert [f["status"] for f in frames] == ["failed", "failed"]
    assert frames[0]["stage"] == "segment" and frames[1]["stage"] == "align"


def test_frame_timing_counts_each_second_once_in_the_innermost_category(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(timing.time, "perf_counter", lambda: now[0])

    def spend(seconds: float) -> None:
        now[0] += seconds

    with timing.timed("writing"):     # outside a frame: nothing is recorded, nothing fails
        spend(1.0)
    with timing.frame_clock() as clock:
        clock.add("reading", 0.5)     # the wait for the scan
        with timing.timed("optimisation"):
            spend(2.0)
            with timing.timed("correspondences"):      # a query inside an LBFGS step
                spend(0.25)
                with timing.timed("correspondences"):  # the same category nested: once
                    spend(0.25)
            spend(1.0)
        with timing.timed("writing"):
            spend(0.125)
        spend(0.375)                  # claimed by nothing
    assert clock.split(4.5) == {"optimisation": 3.0, "correspondences": 0.5, "reading": 0.5,
                                "writing": 0.125, "other": 0.375}
    with pytest.raises(ValueError, match="timing category"):
        with timing.timed("thinking"):
            pass


def test_chunk_windows_own_every_frame_once_and_overlap_before_their_own():
    from clothcap_torch.chunks import chunk_windows
    from clothcap_torch.io.chunk import ChunkError

    assert chunk_windows(list(range(10)), 4, 2) == [(0, 3, 0), (4, 7, 2), (8, 9, 6)]
    assert chunk_windows([3, 5, 8], 2, 1) == [(3, 5, 3), (8, 8, 5)]
    assert chunk_windows(list(range(4)), 10, 3) == [(0, 3, 0)]
    with pytest.raises(ChunkError, match="shorter than a chunk"):
        chunk_windows(list(range(10)), 3, 3)


def test_a_chunked_plan_tracks_later_chunks_with_chunk_0s_templates_and_stitches(
        sequences, tmp_path, capsys):
    """Issue 22: a sequence split into chunks; chunk 1 waits for chunk 0, tracks with copies
    of its templates and alignments from a frame before its own, and the stitched folder is
    one run of the whole sequence, evaluated against its ground truth."""
    from clothcap_torch.io.chunk import read_chunk

    seq, garments = sequences["a"]          # 3 frames: chunk 0 owns 0-1, chunk 1 owns 2
    manifest = tmp_path / "manifest.txt"
    manifest.write_text(f"{seq} {garments}\n")
    root = tmp_path / "root"
    assert main(["plan", str(manifest), "--out", str(root), "--chunk", "2",
                 "--overlap", "1"]) == 0
    capsys.readouterr()
    entries = batch.load_plan(root / "plan.json")
    assert [(e.chunk.first, e.chunk.last, e.chunk.start) for e in entries] == [(0, 1, 0),
                                                                              (2, 2, 1)]
    plan = ["run", "--plan", str(root / "plan.json"), "--threads", "1", *A_POSE]
    assert main(plan + ["--array-index", "1"]) == 2          # before chunk 0: refused
    assert "chunk_000 has not run" in capsys.readouterr().err
    assert not (entries[1].out / "alignment").exists()
    assert main(plan + ["--array-index", "0"]) == 0
    assert main(["stitch", str(root / "plan.json")]) == 2    # chunk 1 not run yet
    assert "chunk_001 has not run" in capsys.readouterr().err
    assert main(plan + ["--array-index", "1"]) == 0
    assert read_chunk(entries[1].out).seed == entries[0].out
    first, later = entries[0].out, entries[1].out
    for rel in ("alignment/template.npz", "garments/template.npz", "undress/mcs.npz",
                "undress/garments.npz"):
        assert (first / rel).read_bytes() == (later / rel).read_bytes(), rel
    align = json.loads((later / "alignment" / "run.json").read_text())
    assert [f["frame_id"] for f in align["frames"]] == [1, 2]      # the overlap frame first
    for frame_id in (1, 2):    # chunk 0 tracked the single mesh through the whole sequence
        name = f"alignment/frames/frame_{frame_id:06d}.npz"
        assert (first / name).read_bytes() == (later / name).read_bytes()
    garments_doc = json.loads((later / "garments" / "run.json").read_text())
    assert [f["frame_id"] for f in garments_doc["frames"]] == [1, 2]
    capsys.readouterr()
    assert main(plan + ["--array-index", "1"]) == 0                 # a rerun skips
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["stages"][0][
        "skipped"] == 2

    assert main(["stitch", str(root / "plan.json")]) == 0
    stitched = root / seq.name
    doc = json.loads((stitched / "run.json").read_text())
    validate(doc, "run")
    assert [(f["frame_id"], f["status"]) for f in doc["frames"]] == [(0, "done"), (1, "done"),
                                                                     (2, "done")]
    seam = doc["chunks"][1]["seam"]
    assert seam["frame_id"] == 1 and set(seam["garments_mm"]) == {"skin", "tshirt",
                                                                   "longpants"}
    assert max(seam["garments_mm"].values()) < 10.0 and seam["alignment_mm"] < 10.0
    for frame_id, owner in ((1, first), (2, later)):    # each frame from the chunk owning it
        name = f"garments/frames/frame_{frame_id:06d}.npz"
        assert (stitched / name).read_bytes() == (owner / name).read_bytes()
    with np.load(stitched / "garments" / "frames" / "frame_000002.npz") as a, \
            np.load(stitched / "garments" / "frames" / "frame_000000.npz") as b:
        assert {k: a[k].shape for k in a} == {k: b[k].shape for k in b}   # one topology
    for stage in ("alignment", "segmentation", "garments", "undress"):
        frames = json.loads((stitched / stage / "run.json").read_text())["frames"]
        assert [f["frame_id"] for f in frames] == [0, 1, 2], stage
    assert main(["evaluate", str(stitched), "--truth", str(seq)]) == 0
    metrics = json.loads((stitched / "metrics.json").read_text())
    assert len(metrics["garments"]["frames"]) == 3
