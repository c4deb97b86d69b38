"""The command line end to end: body info, demo (resumable), errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from clothcap_torch.cli import main
from clothcap_torch.io.schema import SchemaError, validate


def test_body_info_open_model(capsys):
    assert main(["body", "info"]) == 0
    info = json.loads(capsys.readouterr().out)
    validate(info, "body_info", "clothcap body info output")
    assert info["vertices"] == 13348 and info["joints"] == 24 and info["faces"] == 26692
    assert info["shape_components"] >= 20 and info["watertight"] is True
    assert sum(info["parts"].values()) == info["vertices"]
    assert 1.55 < info["stature_m"] < 1.85 and info["rest_pose"] == "A"


def test_body_info_on_an_smpl_file(tmp_path, capsys):
    from conftest import make_smpl_arrays

    arrays = make_smpl_arrays()
    path = tmp_path / "SMPL_NEUTRAL.npz"
    np.savez(path, **{**arrays, "J_regressor": arrays["J_regressor"].toarray()})
    assert main(["body", "info", "--model", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    validate(info, "body_info")
    assert info["vertices"] == 120 and info["pose_blendshapes"] is True
    assert info["rest_pose"] == "T" and info["watertight"] is False


def test_schema_rejects_a_broken_document():
    with pytest.raises(SchemaError, match="vertices"):
        validate({"model": "x"}, "body_info")


def test_body_info_missing_model_is_a_one_line_error(tmp_path, capsys):
    assert main(["body", "info", "--model", str(tmp_path / "nope.pkl")]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "Fix:" in err and "Traceback" not in err


def test_unknown_config_key_is_an_error(capsys):
    assert main(["body", "info", "--set", "body.modle=open"]) == 2
    assert "unknown config key 'body.modle'" in capsys.readouterr().err


def test_a_list_setting_of_the_wrong_kind_is_an_error(capsys):
    assert main(["body", "info", "--set", "multi_cloth.track_sigmas=[a, b]"]) == 2
    err = capsys.readouterr().err
    assert "multi_cloth.track_sigmas" in err and "a list of floats" in err
    assert "Traceback" not in err


def test_demo_writes_resumes_and_keeps_outputs(tmp_path, capsys):
    out = tmp_path / "demo_out"
    assert main(["demo", "--out", str(out), "--frames", "2", "--points", "20000"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]     # where the report is
    assert last == f"report: {(out / 'report' / 'index.html').resolve()}  " \
        f"({(out / 'report' / 'index.html').resolve().as_uri()})"
    summary = json.loads((out / "demo.json").read_text())
    assert summary["frames_written"] == [0, 1]
    assert summary["stages"] == ["synth", "validate", "preview", "align", "segment",
                                 "track_garments", "undress", "evaluate", "retarget", "report"]
    assert summary["metrics"]["alignment"]["scan_to_alignment_mean_mm"]["max"] < 3.0
    assert summary["metrics"]["segmentation"]["accuracy"]["min"] > 0.97
    assert summary["segment"]["done"] == 2 and summary["track_garments"]["failed"] == []
    assert (out / "report" / "index.html").is_file()
    assert not list(out.rglob(".clothcap.lock"))       # no lock file after a clean exit
    assert json.loads((out / "run" / "run.json").read_text())["stages"][-1] == "undress"
    assert summary["undress"]["failed"] == [] and summary["retarget"]["written"] == 6
    assert summary["metrics"]["undress"]["undressed_covered_mm"]["max"] < 10.0
    sheet = out / "run" / "retarget" / "population" / "contact_sheet.png"
    from PIL import Image
    with Image.open(sheet) as image:   # six dressed bodies in a row, rendered from their meshes
        assert image.size[0] >= 1600 and image.size[1] >= 320
    for png in ("labels", "segmentation"):
        assert (out / "preview" / f"frame_000000_{png}.png").stat().st_size > 1000
    scan = trimesh.load(out / "sequence" / "scans" / "frame_000001.ply", process=False)
    assert len(scan.vertices) == 20000
    # a rerun skips finished frames and leaves them untouched
    frame1 = out / "sequence" / "scans" / "frame_000001.ply"
    before = frame1.stat().st_mtime_ns
    (out / "sequence" / "scans" / "frame_000000.ply").unlink()
    assert main(["demo", "--out", str(out), "--frames", "2", "--points", "20000"]) == 0
    summary = json.loads((out / "demo.json").read_text())
    assert summary["frames_written"] == [0] and summary["frames_skipped"] == [1]
    assert frame1.stat().st_mtime_ns == before
    assert not list(out.rglob("*.tmp"))


def test_synth_import_validate_preview_commands(tmp_path, capsys):
    seq = tmp_path / "seq"
    assert main(["synth", str(seq), "--frames", "1", "--points", "5000", "--seed", "1",
                 "--garments", "jersey_shortpants", "--units", "m", "--cut", "crop_top",
                 "--cut", "long_shorts", "--colour", "jersey=teal", "--skin-like",
                 "shortpants", "--skin-tone", "3", "--pattern", "jersey=waves",
                 "--lighting", "flat"]) == 0
    assert json.loads((seq / "sequence.json").read_text())["units"] == "m"
    settings = json.loads((seq / "ground_truth" / "gt.json").read_text())["settings"]
    assert settings["cuts"] == ["crop_top", "long_shorts"] and settings["skin_tone"] == 3
    assert settings["garment_colours"] == ["jersey=teal"]
    assert settings["garment_patterns"] == ["jersey=waves"] and settings["lighting"] == "flat"
    assert settings["skin_like_garment"] == "shortpants"
    assert main(["validate", str(seq)]) == 0
    png = tmp_path / "p.png"
    assert main(["preview", str(seq), "--frame", "0", "--out", str(png), "--color",
                 "labels"]) == 0
    from PIL import Image

    image = np.asarray(Image.open(png))
    assert image.shape == (512, 1024, 3) and (image != 255).any()
    assert main(["preview", str(seq), "--frame", "9", "--out", str(png)]) == 2
    assert main(["synth", str(tmp_path / "x"), "--garments", "tuxedo"]) == 2
    assert "unknown garment configuration" in capsys.readouterr().err


def test_console_script_runs_in_a_subprocess():
    result = subprocess.run([sys.executable, "-m", "clothcap_torch.cli", "body", "info"],
                            capture_output=True, text=True, check=True)
    assert json.loads(result.stdout)["model"] == "open"


def test_run_manifest_example_and_array_contracts(tmp_path):
    from pathlib import Path

    from clothcap_torch.io.schema import check_arrays

    root = Path(__file__).resolve().parents[1]
    example = json.loads((root / "data_schema" / "example-run.json").read_text())
    validate(example, "run", "data_schema/example-run.json")
    broken = {**example, "coordinate_frame": {"units": "mm", "up_axis": "+y"}}
    with pytest.raises(SchemaError, match="coordinate_frame"):
        validate(broken, "run")
    contract = example["artifacts"]["scan_labels"]["arrays"]
    good = tmp_path / "good.npz"
    np.savez(good, scan_labels=np.zeros(10, np.int16), vertex_labels=np.zeros(7, np.int16))
    assert check_arrays(str(good), contract) == {"N": 10, "V": 7}
    with pytest.raises(SchemaError, match="V = 7, elsewhere 13348"):
        check_arrays(str(good), contract, {"V": 13348})
    bad = tmp_path / "bad.npz"
    np.savez(bad, scan_labels=np.zeros(10, np.float32))
    with pytest.raises(SchemaError) as err:
        check_arrays(str(bad), contract)
    assert "missing array 'vertex_labels'" in str(err.value) and "float32" in str(err.value)


def test_our_messages_are_logged_and_the_libraries_info_is_not():
    """``clothcap`` logs its own INFO lines, and a library's (matplotlib's font cache) only
    from WARNING up."""
    code = ("import logging\nfrom clothcap_torch.cli import main\nmain(['body', 'info'])\n"
            "print(logging.getLogger('matplotlib.font_manager').isEnabledFor(logging.INFO),"
            " logging.getLogger('clothcap_torch.demo').isEnabledFor(logging.INFO))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True)
    assert result.stdout.splitlines()[-1] == "False True"


def test_help_names_the_defaults_and_the_shipped_garment_configurations(capsys):
    from clothcap_torch.config import garment_config_names

    with pytest.raises(SystemExit):
        main(["synth", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default 30)" in text and "(default 150000)" in text and "(default 0)" in text
    assert all(name in text for name in garment_config_names())
