"""``clothcap report OUT``: one HTML page to see at a glance what a run produced.

``OUT/report/`` holds, written atomically::

    index.html                 the page (opens from disk: no server, no network)
    (inside index.html)        the tracked garments (or the single mesh, when no garments were
                               tracked) over every finished frame, one colour per part or
                               the garments' colours baked from the scans (two material
                               variants, a switch on the page; ``?colours=scan``), a
                               morph-target GLB (viz/gltf.py) the 3D view plays, with a
                               play/pause button, a frame slider and a download link
                               (``sequence.glb``): embedded, since a page opened from disk
                               may not fetch a file beside it
    model-viewer-umd.min.js    Google's <model-viewer> (Apache-2.0, with three.js), bundled
                               with the package, which shows the GLB interactively
    metrics.png                per-frame residuals, final energies, segmentation confidence
    preview_<id:06d>.png       scan | single mesh | garments, each front and side, for the
                               first and the viewed frame
    sequence.gif               the garments (or the scan) over the sequence, front and side

The page reports the status of every stage (frames done, failed with the reason, seconds) from
the stage manifests, so it also shows a run that is still going or that failed half way. Its
script counts script errors and the viewer's load state into ``body[data-errors]`` and
``body[data-viewer]`` (``loaded`` / ``error``), and the animation's time (s) into
``body[data-time]``, which the headless-browser test reads.
"""

from __future__ import annotations

import base64
import html
import importlib.resources
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..body import BodyModel
from ..config import Config, load_config
from ..errors import ClothCapError
from ..io.layout import STAGE_MANIFESTS, artifact_path, frame_name, load_stage_run, stage_manifest
from ..io.layout import STAGES as LAYOUT
from ..io.sequence import load_sequence
from ..io.writer import atomic_path
from ..segmentation.palette import label_colours
from .preview import parts_over_scan, preview_image, preview_meshes, save_png

VIEWER_JS = "model-viewer-umd.min.js"
GREY = np.array([200, 200, 208], dtype=np.uint8)


def _manifests(out: Path) -> dict[str, dict[str, Any]]:
    docs = {stage: json.loads(stage_manifest(out, stage).read_text())
            for stage in STAGE_MANIFESTS if stage_manifest(out, stage).is_file()}
    if "align" not in docs:
        raise ClothCapError(f"{out} holds no alignment to report on",
                            expected=f"{stage_manifest(out, 'align')}",
                            fix="run `clothcap run` (or `clothcap align`) into it first")
    return docs


def _done(doc: dict[str, Any]) -> list[int]:
    return [f["frame_id"] for f in doc["frames"] if f["status"] == "done"]


def _facing(pose: np.ndarray) -> float:
    """The yaw (rad about +Y) the body faces, from the root's axis-angle (3,)."""
    angle = float(np.linalg.norm(pose))
    if angle < 1e-9:
        return 0.0
    k = pose / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rot = np.eye(3) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross
    forward = rot @ np.array([0.0, 0.0, 1.0])
    return math.atan2(forward[0], forward[2])


def _final_energy(path: Path) -> float | None:
    if not path.is_file():
        return None
    rounds = json.loads(path.read_text())
    return float(sum(rounds[-1]["energies"].values())) if rounds else None


def _series(out: Path, docs: dict[str, dict[str, Any]]) -> dict[str, dict[str, list]]:
    """Per plot, per line: (frame ids, values) of every finished frame."""
    plots: dict[str, dict[str, list]] = {"residual": {}, "energy": {}, "confidence": {}}
    for stage, doc in docs.items():
        for f in doc["frames"]:
            if f["status"] != "done":
                continue
            metrics = f.get("metrics", {})
            for key, value in metrics.items():
                if key.endswith("scan_to_mesh_mean_mm"):
                    name = "single mesh" if stage == "align" else key.split("__")[0]
                    plots["residual"].setdefault(name, [[], []])
                    plots["residual"][name][0].append(f["frame_id"])
                    plots["residual"][name][1].append(value)
            if "confidence" in metrics:
                plots["confidence"].setdefault("segmentation", [[], []])
                plots["confidence"]["segmentation"][0].append(f["frame_id"])
                plots["confidence"]["segmentation"][1].append(metrics["confidence"])
            if "energies" in LAYOUT[stage].artifacts:
                energy = _final_energy(artifact_path(out, stage, "energies", f["frame_id"]))
                if energy is not None:
                    name = {"align": "single mesh", "track_garments": "multi-cloth"}[stage]
                    plots["energy"].setdefault(name, [[], []])
                    plots["energy"][name][0].append(f["frame_id"])
                    plots["energy"][name][1].append(energy)
    return plots


def _label_names(docs: dict[str, dict[str, Any]]) -> list[str]:
    """The run's class names in label order (skin, then the garments), or none before
    segmentation."""
    for stage in ("track_garments", "segment"):
        if "label_set" in docs.get(stage, {}):
            return list(docs[stage]["label_set"]["names"])
    return []


def _class_colours(names: list[str]) -> dict[str, str]:
    """Each class's colour as hex: its colour in the 3D view and the previews
    (``label_colours``), used by the plots and the legend too."""
    return {n: "#%02x%02x%02x" % tuple(int(c) for c in label_colours(np.array([k]))[0])
            for k, n in enumerate(names)}


def _line_colours(names: list[str]) -> dict[str, str]:
    """The colour of each line in the plots: the classes' own, the single mesh's black."""
    return {**_class_colours(names), "single mesh": "#222222", "multi-cloth": "#666666",
            "segmentation": "#222222"}


def _legend(names: list[str]) -> str:
    """An HTML legend of the classes' colours (3D view, previews, plots)."""
    if not names:
        return ""
    items = "".join(
        f'<span class="swatch" style="background:{colour}"></span>{html.escape(name)} '
        for name, colour in _class_colours(names).items())
    return ('<p class="legend">Colours, the same in the 3D view, the previews\' garments panel '
            f"and the plots: {items}</p>")


def _metrics_png(path: Path, plots: dict[str, dict[str, list]],
                 colours: dict[str, str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib.ticker import MaxNLocator

    titles = {"residual": "mean scan-to-mesh distance (mm)",
              "energy": "final energy of each frame's fit / its first frame's",
              "confidence": "segmentation: mean colour posterior"}
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.6))
    for ax, (key, lines) in zip(axes, plots.items()):
        for name, (x, y) in lines.items():
            if key == "energy":   # the stages' energies differ by orders of magnitude
                y = np.asarray(y) / y[0] if y[0] > 0 else y
            ax.plot(x, y, marker="o", markersize=3, label=name, color=colours.get(name))
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_title(titles[key], fontsize=10)
        ax.set_xlabel("frame")
        if key == "confidence" and lines:   # from 0.8: noise in the fourth digit stays flat
            low = min(min(y) for _, y in lines.values())
            ax.set_ylim(min(0.8, low - 0.02), 1.005)
        if lines:
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "not run", ha="center", va="center", transform=ax.transAxes)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)


def _glb(out: Path, seq, frame_ids: list[int], faces: np.ndarray, fps: float,
         garments: bool, config: Config) -> bytes:
    """The 3D view's GLB: every tracked part in its part colour, the garments also in their
    colours baked from the scans (a second material variant, :func:`.export.texture_garments`),
    or the single mesh A_k in grey, over ``frame_ids``, as a morph-target animation
    (:func:`.gltf.gltf_bytes`)."""
    from .export import AnimatedMesh, Animation, texture_garments, tracked_part_meshes
    from .gltf import gltf_bytes

    if garments:
        meshes = tracked_part_meshes(out, frame_ids)
        texture_garments(out, seq, meshes, frame_ids, config)
        return gltf_bytes(Animation(fps, frame_ids, meshes), variants=True)
    frames = []
    for frame_id in frame_ids:
        with np.load(artifact_path(out, "align", "alignment", frame_id)) as data:
            frames.append(data["vertices"])
    meshes = [AnimatedMesh("alignment", np.asarray(faces, np.int64),
                           np.stack(frames).astype(np.float32),
                           tuple(float(c) / 255 for c in GREY))]
    return gltf_bytes(Animation(fps, frame_ids, meshes))


def _previews(out: Path, seq, frame_id: int, faces: np.ndarray, garments: bool
              ) -> np.ndarray:
    """scan | single mesh | garments (front and side each) of one frame, one image."""
    index = [f.frame_id for f in seq.frames].index(frame_id)
    scan = seq.read_frame(index)
    with np.load(artifact_path(out, "align", "alignment", frame_id)) as data:
        vertices, yaw = data["vertices"], _facing(data["pose"][:3])
    colours = scan.colors if scan.colors is not None else np.tile(GREY, (scan.num_points, 1))
    panels = [preview_image(scan.points, colours, yaw, size=320)]
    grey = np.tile(GREY.astype(np.float64), (len(vertices), 1))
    panels.append(preview_meshes([(vertices.astype(np.float64), faces, grey)],
                                 facing_yaw=yaw, size=320))
    if garments:
        meshes, veil = parts_over_scan(scan.points, out, frame_id)
        panels.append(preview_meshes(meshes, veil, yaw, size=320))
    return np.concatenate(panels, axis=1)


def _gif(path: Path, out: Path, seq, frame_ids: list[int], garments: bool,
         max_frames: int, fps: float) -> int:
    from PIL import Image

    picked = [frame_ids[i] for i in np.unique(np.linspace(
        0, len(frame_ids) - 1, min(max_frames, len(frame_ids))).round().astype(int))]
    ids = [f.frame_id for f in seq.frames]
    with np.load(artifact_path(out, "align", "alignment", picked[0])) as data:
        yaw = _facing(data["pose"][:3])
    images = []
    for frame_id in picked:
        scan = seq.read_frame(ids.index(frame_id))
        if garments:
            meshes, veil = parts_over_scan(scan.points, out, frame_id)
            image = preview_meshes(meshes, veil, yaw, size=256)
        else:
            colours = scan.colors if scan.colors is not None else \
                np.tile(GREY, (scan.num_points, 1))
            image = preview_image(scan.points, colours, yaw, size=256)
        images.append(Image.fromarray(image))
    with atomic_path(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=int(1000 / fps), loop=0)
    return len(images)


def _title(seq, docs: dict[str, dict[str, Any]]) -> str:
    """What the page is about: the scans' folder name, and the garment configuration once
    segmented (``tshirt_longpants``), not the output folder's name (``run``)."""
    garments = docs.get("segment", {}).get("input", {}).get("garments", {}).get("name")
    return seq.root.name + (f", {garments}" if garments else "")


def _status_table(docs: dict[str, dict[str, Any]]) -> str:
    rows = []
    for stage, doc in docs.items():
        states = [f["status"] for f in doc["frames"]]
        seconds = [f["seconds"] for f in doc["frames"] if "seconds" in f]
        rows.append(f"<tr><td>{stage}</td><td>{states.count('done')}</td>"
                    f"<td>{states.count('failed')}</td><td>{states.count('pending')}</td>"
                    f"<td>{np.median(seconds) if seconds else float('nan'):.2f}</td></tr>")
    failures = [f"<li>frame {f['frame_id']} ({stage}): {html.escape(f.get('error', ''))}</li>"
                for stage, doc in docs.items() for f in doc["frames"]
                if f["status"] == "failed"]
    table = ("<table><tr><th>stage</th><th>done</th><th>failed</th><th>pending</th>"
             "<th>median s/frame</th></tr>" + "".join(rows) + "</table>")
    return table + (f"<h3>Failed frames</h3><ul>{''.join(failures)}</ul>" if failures else "")


def _quality(out: Path) -> str:
    """The quality flags of ``OUT/run.json`` (clothcap run): a count, and a list of the flagged
    frames with their flags."""
    path = out / "run.json"
    if not path.is_file():
        return ("<h2>Quality</h2><p>No quality flags: they are computed by <code>clothcap run"
                "</code> (this folder has no <code>run.json</code>).</p>")
    frames = json.loads(path.read_text())["frames"]
    flagged = [f for f in frames if f.get("flags")]
    items = "".join(f"<li>frame {f['frame_id']}: " + "; ".join(
        f"<b>{html.escape(g['stage'])}.{html.escape(g['flag'])}</b> "
        f"{html.escape(g['detail'])}" for g in f["flags"]) + "</li>" for f in flagged)
    head = (f"<h2 id=\"quality\">Quality: {len(flagged)} of {len(frames)} frames flagged</h2>"
            "<p>From figures that need no ground truth; thresholds in the configuration's "
            "<code>quality</code> section.</p>")
    return head + (f"<ul class=\"flags\">{items}</ul>" if items else "")


#: What the report shows of ``OUT/metrics.json`` (``clothcap evaluate``, the demo): per stage,
#: metric-name prefixes with their reading, and whether a larger value is better (the worst
#: frame is then the least).
TRUTH_ROWS: dict[str, list[tuple[str, str, bool]]] = {
    "alignment": [("scan_to_alignment_mean_mm", "single mesh: mean scan-to-mesh (mm)", False),
                  ("scan_to_alignment_p95_mm", "single mesh: p95 scan-to-mesh (mm)", False),
                  ("mpjpe_mm", "body: joint position error (mm)", False),
                  ("body_v2v_mean_mm", "body: vertex error (mm)", False)],
    "segmentation": [("accuracy", "segmentation: share of points right", True),
                     ("iou_", "segmentation: IoU of {}", True),
                     ("rings_found_and_named", "segmentation: rings found and named", True),
                     ("ring_error_mean_mm", "segmentation: mean ring error (mm)", False)],
    "garments": [("scan_to_mesh_mm_", "garments: {} mean scan-to-mesh (mm)", False),
                 ("drift_mm_", "garments: {} drift from the true surface point (mm)", False),
                 ("penetration_p99_mm_", "garments: {} p99 depth inside the body (mm)", False),
                 ("flipped_faces_", "garments: {} flipped faces", False)],
    "undress": [("undressed_skin_mm", "undressed body: distance to the true skin (mm)", False),
                ("undressed_covered_mm", "undressed body: distance to the true body under the "
                 "cloth (mm)", False)]}


def _truth(out: Path) -> str:
    """The metrics against the ground truth (``OUT/metrics.json``, written by ``clothcap
    evaluate`` and the demo) as a table: mean and worst frame per metric; nothing when the run
    was not evaluated (real scans have no truth)."""
    path = out / "metrics.json"
    if not path.is_file():
        return ""
    doc = json.loads(path.read_text())
    rows = []
    for stage, wanted in TRUTH_ROWS.items():
        summary = doc.get(stage, {}).get("summary", {})
        for prefix, reading, larger_better in wanted:
            for key in sorted(k for k in summary if k == prefix or (
                    prefix.endswith("_") and k.startswith(prefix))):
                figure = summary[key]
                if not isinstance(figure, dict):
                    continue
                worst = figure["min"] if larger_better else figure["max"]
                digits = 3 if larger_better and "rings" not in key else 1
                rows.append(f"<tr><td>{html.escape(reading.format(key[len(prefix):]))}</td>"
                            f"<td>{figure['mean']:.{digits}f}</td>"
                            f"<td>{worst:.{digits}f}</td></tr>")
    if not rows:
        return ""
    frames = doc.get("alignment", {}).get("frames_evaluated")
    return ("<h2 id=\"truth\">Against the ground truth</h2><p>This sequence has ground truth "
            f"(a synthetic one): the figures of <code>metrics.json</code>"
            f"{f' over {frames} frames' if frames else ''}, the mean over the frames and the "
            "worst frame's.</p><table><tr><th>metric</th><th>mean</th><th>worst frame</th>"
            "</tr>" + "".join(rows) + "</table>")


COLOURS = """<p><label>garment colours: <select id="colours">
  <option value="part colours">part colours (the legend)</option>
  <option value="scan colours">scan colours (textures baked from the scans)</option>
</select></label></p>"""

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>clothcap report: {title}</title>
<script>
  window.reportErrors = 0;
  function reportError() {{
    window.reportErrors += 1;
    if (document.body) document.body.dataset.errors = String(window.reportErrors);
  }}
  window.addEventListener("error", reportError, true);   // script errors, failed resources
  window.addEventListener("unhandledrejection", reportError);
  const consoleError = console.error;
  console.error = function () {{ reportError(); consoleError.apply(console, arguments); }};
</script>
<script src="{viewer_js}"></script>
<style>
  body {{ font-family: sans-serif; margin: 16px; color: #222; }}
  model-viewer {{ width: 640px; height: 560px; background: #f2f2f5; display: block; }}
  table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #ccc; padding: 3px 8px; }}
  img {{ max-width: 100%; }}
  .swatch {{ display: inline-block; width: 14px; height: 14px; margin: 0 4px -2px 10px;
            border: 1px solid #888; }}
</style></head>
<body data-errors="0" data-viewer="pending">
<h1>clothcap report: {title}</h1>
<p>{summary}</p>
{quality}
<model-viewer id="viewer" src="{glb_uri}" camera-controls auto-rotate animation-name="capture"
  alt="{view_what} over the sequence" shadow-intensity="0"></model-viewer>
<p><button id="play" type="button">play</button>
  <input id="frame" type="range" min="0" max="{last_index}" value="{start_index}"
    aria-label="frame"> frame <span id="frame-id">{frame_id}</span>:
  {view_what} over the {frame_count} finished frames, interactive (drag to turn, scroll to
  zoom; <code>?frame=ID</code> opens at a frame, <code>?play=1</code> plays);
  <a id="download" download="{glb_name}" href="#">download the GLB</a>.</p>
{colours}
{legend}
{status}
{truth}
<h2>Per-frame metrics</h2><img src="metrics.png" alt="per-frame metrics">
<h2>Previews</h2><p>scan | single mesh | garments, each front and side</p>
{previews}
<h2>Sequence</h2><img src="sequence.gif" alt="the sequence">
<script>
  const viewer = document.getElementById("viewer");
  const slider = document.getElementById("frame"), label = document.getElementById("frame-id");
  const button = document.getElementById("play");
  const IDS = {frame_ids}, FPS = {fps};
  // the garments' colours: the part colours of the legend, or those baked from the scans
  // (the GLB's material variants; ?colours=scan opens with them)
  const colours = document.getElementById("colours");
  if (colours) colours.addEventListener("change", function () {{
    viewer.variantName = colours.value;
  }});
  // the download: the page's own GLB (its data URI, as a Blob: a URL of 10 MB is too long
  // for a link), so the report holds it once
  const download = document.getElementById("download");
  download.addEventListener("click", function (event) {{
    if (download.getAttribute("href") !== "#") return;
    event.preventDefault();
    const text = atob(viewer.getAttribute("src").split(",", 2)[1]);
    const bytes = new Uint8Array(text.length);
    for (let i = 0; i < text.length; i += 1) bytes[i] = text.charCodeAt(i);
    download.href = URL.createObjectURL(new Blob([bytes], {{type: "model/gltf-binary"}}));
    download.click();
  }});
  document.body.dataset.errors = String(window.reportErrors);
  // frame k's time: half a frame in (the morph weights step at each frame's time; the GLB
  // holds the last frame for one frame after it)
  function timeOf(k) {{
    return (IDS[k] - IDS[0] + 0.5) / FPS;
  }}
  function indexOf(t) {{
    let k = 0;
    while (k + 1 < IDS.length && (IDS[k + 1] - IDS[0]) / FPS <= t + 1e-6) k += 1;
    return k;
  }}
  // the time a paused view must show: set again until the viewer holds it (a time set
  // before its animation is ready is dropped)
  let wanted = null;
  function show(k) {{
    wanted = timeOf(k);
    viewer.pause();
    viewer.currentTime = wanted;
    slider.value = String(k);
    label.textContent = String(IDS[k]);
    button.textContent = "play";
  }}
  function play() {{
    wanted = null;
    viewer.play();
    button.textContent = "pause";
  }}
  slider.addEventListener("input", function () {{ show(Number(slider.value)); }});
  button.addEventListener("click", function () {{
    if (viewer.paused) play();
    else show(indexOf(viewer.currentTime));
  }});
  setInterval(function () {{
    if (wanted !== null && Math.abs(viewer.currentTime - wanted) > 1e-4) {{
      viewer.pause();
      viewer.currentTime = wanted;
    }}
    document.body.dataset.time = viewer.currentTime.toFixed(3);
    document.body.dataset.variant = viewer.variantName || "";
    if (!viewer.paused) {{
      const k = indexOf(viewer.currentTime);
      slider.value = String(k);
      label.textContent = String(IDS[k]);
    }}
  }}, 50);
  viewer.addEventListener("load", function () {{
    const query = new URLSearchParams(window.location.search);
    if (query.has("frame") || query.has("play")) viewer.removeAttribute("auto-rotate");
    document.body.dataset.variants = (viewer.availableVariants || []).join("|");
    if (colours && query.get("colours") === "scan") {{
      colours.value = "scan colours";
      viewer.variantName = "scan colours";
    }}
    if (query.has("play")) play();
    else show(query.has("frame") ? Math.max(0, IDS.indexOf(Number(query.get("frame"))))
                                 : {start_index});
    document.body.dataset.viewer = "loaded";
  }});
  viewer.addEventListener("error", function () {{
    document.body.dataset.viewer = "error";
    reportError();
  }});
</script>
</body></html>
"""


def write_report(out: str | Path, model: BodyModel, frame_id: int | None = None,
                 gif_frames: int = 40, gif_fps: float = 8.0,
                 report_dir: str | Path | None = None, config: Config | None = None
                 ) -> dict[str, Any]:
    """Write ``OUT/report/`` (see the module docstring; ``report_dir`` another folder for it)
    and describe it; ``model`` is the run's body model, ``frame_id`` the frame shown in 3D
    (default: the last one with garments, else the last aligned one), ``config`` the settings
    of the garments' textures (``export``, ``retarget.uv_resolution``; default: the shipped
    defaults)."""
    config = load_config() if config is None else config

    out = Path(out)
    docs = _manifests(out)
    load_stage_run(stage_manifest(out, "align"), model, f"clothcap align SCAN_DIR --out {out}")
    seq = load_sequence(docs["align"]["input"]["manifest"])
    garments = "track_garments" in docs and bool(_done(docs["track_garments"]))
    shown = _done(docs["track_garments"]) if garments else _done(docs["align"])
    if not shown:
        raise ClothCapError(f"no frame of {out} was aligned", fix="see its run.json for why")
    if frame_id is None:
        frame_id = shown[-1]
    elif frame_id not in shown:
        raise ClothCapError(f"frame {frame_id} is not finished in {out}",
                            expected=f"one of {shown[:10]}{' ...' if len(shown) > 10 else ''}")
    faces = model.data.faces
    report = out / "report" if report_dir is None else Path(report_dir)
    fps = float(docs["align"]["fps"])
    glb = _glb(out, seq, shown, faces, fps, garments, config)
    glb_name = "sequence.glb"     # the download's name: the page holds the GLB
    source = importlib.resources.files("clothcap_torch.viz") / "vendor" / VIEWER_JS
    with atomic_path(report / VIEWER_JS) as tmp:
        tmp.write_bytes(source.read_bytes())
    names = _label_names(docs)
    _metrics_png(report / "metrics.png", _series(out, docs), _line_colours(names))
    preview_ids = sorted({shown[0], frame_id})
    for k in preview_ids:
        save_png(report / (frame_name(k, "preview") + ".png"),
                 _previews(out, seq, k, faces, garments))
    gif_count = _gif(report / "sequence.gif", out, seq, shown, garments, gif_frames, gif_fps)
    frames = len(docs["align"]["frames"])
    summary = (f"{html.escape(str(seq.root))}: {frames} frames at {docs['align']['fps']:g} fps; "
               f"body model {html.escape(model.name)}; stages {', '.join(docs)}.")
    page = PAGE.format(
        title=html.escape(_title(seq, docs)), viewer_js=VIEWER_JS, glb_name=glb_name,
        glb_uri="data:model/gltf-binary;base64," + base64.b64encode(glb).decode(),
        view_what="the tracked garments" if garments else "the single-mesh alignment",
        frame_id=frame_id, frame_ids=json.dumps(shown), fps=repr(fps),
        start_index=shown.index(frame_id), last_index=len(shown) - 1, frame_count=len(shown),
        summary=summary, quality=_quality(out), status=_status_table(docs),
        truth=_truth(out), colours=COLOURS if garments else "",
        legend=_legend(names),
        previews="".join(f"<h3>frame {k}</h3><img src=\"{frame_name(k, 'preview')}.png\" "
                         f"alt=\"frame {k}\">" for k in preview_ids))
    with atomic_path(report / "index.html") as tmp:
        tmp.write_text(page)
    return {"html": str(report / "index.html"), "glb_bytes": len(glb),
            "frame": frame_id, "garments": garments, "gif_frames": gif_count,
            "previews": [str(report / (frame_name(k, "preview") + ".png")) for k in preview_ids]}


__all__ = ["write_report"]
