"""The ``clothcap`` command line.

Commands:
  clothcap body info [--model open|PATH]   describe a body model as JSON
  clothcap demo --out DIR                  the main job on the embedded default
  clothcap synth OUT [--garments C ...]    write a synthetic clothed 4D sequence + ground truth
  clothcap import DIR [--units ...]        write sequence.json for a folder of scans
  clothcap validate DIR                    list every problem of a scan folder (exit 0 if clean)
  clothcap preview DIR --frame K --out PNG render a frame, front and side
  clothcap align SCAN_DIR --out OUT        single-mesh alignment and tracking (paper 5.1)
  clothcap segment OUT --garments CONFIG   garment segmentation of an aligned sequence (5.2)
  clothcap track-garments OUT              multi-cloth alignment of a segmented sequence (5.3)
  clothcap undress OUT [--mcs-scan SCAN]   minimally clothed and undressed shapes,
                                           D_dyna and D_cloth (paper 5.4, Eq. 22-23)
  clothcap retarget OUT --target T         dress other bodies (Eq. 24-25) [--poses FILE]
  clothcap dress-population OUT --n 50     dress sampled body shapes, with a contact sheet
  clothcap reshape OUT --beta K=+2         the subject made fatter or thinner
  clothcap evaluate OUT --truth GT_DIR     every finished stage vs synthetic truth
  clothcap run SCAN_DIR --garments C --out OUT   every landed stage, resumable (OUT/run.json)
  clothcap run --plan ROOT/plan.json [--array-index I]   one entry of a batch plan
  clothcap plan MANIFEST.txt --out ROOT    a job table of many sequences (ROOT/plan.json)
  clothcap slurm MANIFEST.txt --out ROOT   the plan plus an sbatch array script [--submit]
  clothcap report OUT                      an HTML page of a run: metrics, previews, 3D view

Every command takes ``--config FILE``, ``--set section.key=value`` (repeatable), ``--device`` and
``--threads``. Errors of bad input print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from .errors import ClothCapError

log = logging.getLogger("clothcap_torch")


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML file overriding configs/default.yaml")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE", help="override one config value")
    parser.add_argument("--device", default=None, help="torch device (default: cpu)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def _frame_flags(parser: argparse.ArgumentParser) -> None:
    """The options of every stage that walks a sequence's frames."""
    parser.add_argument("--force", action="store_true", help="start over, ignoring outputs")
    parser.add_argument("--workers", type=int, default=1, help="frame prefetch processes")
    parser.add_argument("--fail-fast", action="store_true", help="stop at the first failure")


def _manifest_args(parser: argparse.ArgumentParser) -> None:
    """The arguments of the commands that read a manifest of sequences."""
    parser.add_argument("manifest", type=Path,
                        help="text file, one 'SCAN_DIR [GARMENTS [NAME]]' per line")
    parser.add_argument("--out", type=Path, required=True, help="ROOT: one output folder each")
    parser.add_argument("--garments", default=None, help="for lines that name none")


def _config(args: argparse.Namespace, extra: list[str] | None = None):
    from .config import load_config

    overrides = list(args.overrides)
    if args.device is not None:
        overrides.append(f"runtime.device={args.device}")
    if args.threads is not None:
        overrides.append(f"runtime.threads={args.threads}")
    overrides += extra or []
    return load_config(args.config, overrides)


def _body_model(config):
    """Apply the runtime settings and load the configured body model on their device."""
    from .body import load_body_model

    device = config.runtime.apply()
    return load_body_model(config.body.model, num_betas=config.body.num_betas,
                           dtype=config.runtime.torch_dtype, device=device)


def _cmd_body_info(args: argparse.Namespace) -> int:
    from .body.info import body_info

    extra = [f"body.model={args.model}"] if args.model is not None else []
    model = _body_model(_config(args, extra))
    print(json.dumps(body_info(model), indent=2))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    extra = [f"demo.{key}={value}" for key, value in (("frames", args.frames),
                                                      ("points", args.points))
             if value is not None]
    summary = run_demo(args.out, _config(args, extra), force=args.force)
    log.info("demo: wrote %d frames, skipped %d finished ones, into %s",
             len(summary["frames_written"]), len(summary["frames_skipped"]), args.out)
    print(json.dumps({k: summary[k] for k in ("stages", "frames_written", "frames_skipped")}))
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .synth import synthesize

    extra = [f"synth.{key}={value}" for key, value in (
        ("garments", args.garments), ("frames", args.frames), ("points", args.points),
        ("seed", args.seed), ("units", args.units), ("motion", args.motion),
        ("speed", args.speed), ("fps", args.fps), ("start", args.start),
        ("first_pose", args.first_pose), ("skin_like_garment", args.skin_like),
        ("skin_tone", args.skin_tone)) if value is not None]
    extra += [f"synth.{key}={json.dumps(values)}" for key, values in (
        ("cuts", args.cuts), ("garment_colours", args.colours)) if values]
    config = _config(args, extra)
    config.runtime.apply()
    with tqdm(total=config.synth.frames, desc="synth", unit="frame") as bar:
        summary = synthesize(args.out, config.synth, force=args.force,
                             progress=lambda k: bar.update(1))
    print(json.dumps(summary))
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from .io.sequence import import_folder

    manifest = import_folder(args.dir, units=args.units, fps=args.fps, up_axis=args.up_axis,
                             layout=args.layout)
    print(json.dumps({"manifest": str(Path(args.dir) / "sequence.json"),
                      "frames": len(manifest["frames"]), "units": manifest["units"],
                      "up_axis": manifest["up_axis"], "layout": manifest["source"]["dataset"]}))
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    from .io.sequence import validate_sequence

    _config(args)   # a bad --config or --set is an error here too
    problems = validate_sequence(args.dir)
    for problem in problems:
        print(problem)
    if problems:
        print(f"{len(problems)} problem(s) in {args.dir}", file=sys.stderr)
        return 1
    print(f"{args.dir}: clean")
    return 0


def _cmd_preview(args: argparse.Namespace) -> int:
    import numpy as np

    from .io.sequence import load_sequence
    from .segmentation.palette import label_colours
    from .viz.preview import preview_image, save_png

    seq = load_sequence(args.dir)
    ids = [f.frame_id for f in seq.frames]
    if args.frame not in ids:
        raise ClothCapError(f"frame {args.frame} is not in {args.dir}",
                            expected=f"one of {ids[:10]}{' ...' if len(ids) > 10 else ''}")
    scan = seq.read_frame(ids.index(args.frame))
    if args.color == "labels":
        labels = scan.labels
        if args.segmentation is not None:
            seg = (Path(args.segmentation) / "segmentation" / "frames"
                   / f"frame_{args.frame:06d}.npz")
            if not seg.is_file():
                raise ClothCapError(f"no segmentation of frame {args.frame} in "
                                    f"{args.segmentation}", fix="run `clothcap segment` first")
            with np.load(seg) as data:
                labels = data["point_labels"].astype(np.int32)
        elif labels is None and seq.ground_truth is not None:
            gt = seq.ground_truth / "frames" / f"frame_{args.frame:06d}.npz"
            if gt.is_file():
                with np.load(gt) as data:
                    labels = data["labels"].astype(np.int32)
        if labels is None:
            raise ClothCapError(f"no labels for frame {args.frame} of {args.dir}",
                                fix="use --color scan, or a sequence with labels")
        colours = label_colours(labels)
    elif args.color == "parts":
        from .viz.preview import parts_over_scan

        points, colours = parts_over_scan(scan.points, args.garments, args.frame)
        save_png(args.out, preview_image(points, colours, size=args.size))
        print(json.dumps({"png": str(args.out), "frame": args.frame, "points": len(points)}))
        return 0
    else:
        if scan.colors is None:
            raise ClothCapError(f"frame {args.frame} of {args.dir} has no colours",
                                fix="use --color labels")
        colours = scan.colors
    save_png(args.out, preview_image(scan.points, colours, size=args.size))
    print(json.dumps({"png": str(args.out), "frame": args.frame, "points": scan.num_points}))
    return 0


def _cmd_align(args: argparse.Namespace) -> int:
    from .stages.sequence import align_sequence

    config = _config(args)
    model = _body_model(config)
    result = align_sequence(args.scan_dir, args.out, model, config, force=args.force,
                            workers=args.workers, fail_fast=args.fail_fast)
    print(json.dumps(result))
    return 0 if not result["failed"] else 3


def _cmd_segment(args: argparse.Namespace) -> int:
    from .stages.segment import segment_sequence
    from .io.layout import stage_manifest

    config = _config(args)
    model = _body_model(config)
    result = segment_sequence(args.out, args.garments, model, config, force=args.force,
                              workers=args.workers, fail_fast=args.fail_fast)
    if result["flagged"]:
        log.warning("segment: %d frame(s) flagged low-confidence (see %s): %s",
                    len(result["flagged"]), stage_manifest(args.out, "segment"),
                    result["flagged"][:10])
    print(json.dumps(result))
    return 0 if not result["failed"] else 3


def _cmd_track_garments(args: argparse.Namespace) -> int:
    from .stages.multi_cloth import track_garments_sequence

    config = _config(args)
    model = _body_model(config)
    result = track_garments_sequence(args.out, model, config, force=args.force,
                                     workers=args.workers, fail_fast=args.fail_fast)
    print(json.dumps(result))
    return 0 if not result["failed"] else 3


def _cmd_undress(args: argparse.Namespace) -> int:
    from .stages.retarget import undress_sequence

    config = _config(args)
    model = _body_model(config)
    result = undress_sequence(args.out, model, config, mcs_scan=args.mcs_scan,
                              from_sequence=args.mcs_from_sequence, force=args.force,
                              workers=args.workers, fail_fast=args.fail_fast)
    print(json.dumps(result))
    return 0 if not result["failed"] else 3


def _frames_arg(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise ClothCapError(f"--frames {text!r}", expected="comma-separated frame ids",
                            fix="e.g. --frames 0,5,10") from exc


def _cmd_retarget(args: argparse.Namespace) -> int:
    from .stages.retarget import retarget

    config = _config(args)
    model = _body_model(config)
    result = retarget(args.out, model, config, target=args.target, poses=args.poses,
                      name=args.name, seed=args.seed, force=args.force,
                      frames=_frames_arg(args.frames))
    print(json.dumps(result))
    return 0


def _cmd_dress_population(args: argparse.Namespace) -> int:
    from .pipeline import dress_population

    config = _config(args)
    model = _body_model(config)
    result = dress_population(args.out, args.n, args.seed, _frames_arg(args.frames), args.name,
                              config, model, force=args.force)
    print(json.dumps(result))
    return 0


def _cmd_reshape(args: argparse.Namespace) -> int:
    from .stages.retarget import retarget

    changes = {}
    for item in args.beta:
        key, _, value = item.partition("=")
        try:
            changes[int(key)] = float(value)
        except ValueError as exc:
            raise ClothCapError(f"--beta {item!r}", expected="INDEX=CHANGE",
                                fix="e.g. --beta 0=+2") from exc
    config = _config(args)
    model = _body_model(config)
    result = retarget(args.out, model, config, poses=args.poses, name=args.name,
                      force=args.force, frames=_frames_arg(args.frames), reshape=changes)
    print(json.dumps(result))
    return 0


#: the command that makes each stage's outputs, for the messages of ``clothcap evaluate``
_STAGE_COMMANDS = {"align": "clothcap align SCAN_DIR --out OUT",
                   "segment": "clothcap segment OUT --garments CONFIG",
                   "track_garments": "clothcap track-garments OUT",
                   "undress": "clothcap undress OUT"}


def _evaluate_stage(out: Path, stage: str, evaluate) -> dict:
    """``evaluate()`` of one stage's outputs; a stage with no finished frame, or whose files
    are partly missing (a run stopped or cleaned up midway), is a typed error naming it."""
    from .io.layout import stage_manifest

    manifest = stage_manifest(out, stage)
    if not manifest.is_file():
        raise ClothCapError(f"no {stage} outputs in {out} ({manifest} is missing)",
                            fix=f"run `{_STAGE_COMMANDS[stage]}` first")
    try:
        doc = json.loads(manifest.read_text())
        done = [f for f in doc["frames"] if f["status"] == "done"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ClothCapError(f"{manifest} is not a readable stage manifest",
                            got=f"{type(exc).__name__}: {exc}",
                            fix=f"run `{_STAGE_COMMANDS[stage]}` again") from exc
    if not done:
        raise ClothCapError(f"stage {stage} of {out} has no finished frame to evaluate",
                            got=f"{len(doc['frames'])} frames, none done",
                            fix=f"run `{_STAGE_COMMANDS[stage]}` (its frames' errors are in "
                                f"{manifest})")
    try:
        return evaluate()
    except (FileNotFoundError, KeyError, IndexError) as exc:
        raise ClothCapError(f"stage {stage} of {out} is incomplete: it cannot be evaluated",
                            got=f"{type(exc).__name__}: {exc}",
                            fix=f"finish it with `{_STAGE_COMMANDS[stage]}` (or --force it)"
                            ) from exc


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .body import load_body_model
    from .eval.alignment import evaluate_alignment
    from .eval.segmentation import evaluate_segmentation
    from .io.writer import write_json
    from .io.layout import stage_manifest

    config = _config(args)
    config.runtime.apply()
    model = load_body_model(config.body.model, num_betas=config.body.num_betas)
    out = Path(args.out)
    metrics = {"alignment": _evaluate_stage(
        out, "align", lambda: evaluate_alignment(out, args.truth, model))}
    if stage_manifest(out, "segment").is_file():
        metrics["segmentation"] = _evaluate_stage(
            out, "segment", lambda: evaluate_segmentation(out, args.truth))
    if stage_manifest(out, "track_garments").is_file():
        from .eval.garments import evaluate_garments

        metrics["garments"] = _evaluate_stage(
            out, "track_garments", lambda: evaluate_garments(out, args.truth, model))
    if stage_manifest(out, "undress").is_file():
        from .eval.retarget import evaluate_undress

        metrics["undress"] = _evaluate_stage(
            out, "undress", lambda: evaluate_undress(out, args.truth, model))
    write_json(out / "metrics.json", metrics)
    print(json.dumps({stage: m["summary"] for stage, m in metrics.items()}, indent=2))
    return 0


def _stage_table(stages) -> str:
    rows = [f"{'stage':<16}{'done':>6}{'skipped':>9}{'failed':>8}{'seconds':>10}{'frames/s':>10}"]
    for s in stages:
        fps = s.frames_per_second
        rows.append(f"{s.stage:<16}{len(s.done):>6}{len(s.skipped):>9}{len(s.failed):>8}"
                    f"{s.seconds:>10.1f}{'-' if fps is None else f'{fps:.3f}':>10}")
    return "\n".join(rows)


def _cmd_run(args: argparse.Namespace) -> int:
    from .batch import plan_entry
    from .pipeline import run

    if args.plan is not None:
        if args.scan_dir is not None or args.garments is not None or args.out is not None:
            raise ClothCapError("clothcap run takes either --plan or SCAN_DIR --garments --out",
                                got="both", fix="drop SCAN_DIR, --garments and --out")
        entry = plan_entry(args.plan, args.array_index)
        scan_dir, garments, out = entry.scan_dir, entry.garments, entry.out
        log.info("run: plan entry %d (%s) -> %s", entry.index, entry.name, out)
    else:
        missing = [name for name, value in (("SCAN_DIR", args.scan_dir),
                                            ("--garments", args.garments),
                                            ("--out", args.out)) if value is None]
        if missing:
            raise ClothCapError("clothcap run needs SCAN_DIR, --garments and --out",
                                got=f"no {', '.join(missing)}",
                                fix="pass them, or --plan ROOT/plan.json [--array-index I]")
        if args.array_index is not None:
            raise ClothCapError("--array-index needs --plan", fix="pass --plan ROOT/plan.json")
        scan_dir, garments, out = args.scan_dir, args.garments, args.out
    config = _config(args)
    model = _body_model(config)
    result = run(scan_dir, garments, out, config, model, force=args.force,
                 workers=args.workers, fail_fast=args.fail_fast, mcs_scan=args.mcs_scan)
    print(_stage_table(result.stages), file=sys.stderr)
    for frame in result.frames:
        if frame["status"] == "failed":
            log.warning("frame %d failed in %s: %s", frame["frame_id"], frame["stage"],
                        frame.get("error", ""))
    print(json.dumps({"out": str(out), "run": str(result.manifest),
                      "frames": len(result.frames), "failed": result.failed,
                      "stages": [s.record() for s in result.stages]}))
    return 0 if result.ok else 3


def _cmd_plan(args: argparse.Namespace) -> int:
    from .batch import load_plan, make_plan

    plan = make_plan(args.manifest, args.out, args.garments)
    entries = load_plan(plan)
    print(json.dumps({"plan": str(plan), "entries": len(entries),
                      "run": f"clothcap run --plan {plan} --array-index I  "
                             f"(I in 0..{len(entries) - 1})"}))
    return 0


def _cmd_slurm(args: argparse.Namespace) -> int:
    from .batch import plan_status, submit, wait, write_sbatch

    extra = [] if args.config is None else ["--config", str(args.config.resolve())]
    for override in args.overrides:
        extra += ["--set", override]
    if args.device is not None:
        extra += ["--device", args.device]
    script, count = write_sbatch(args.manifest, args.out, args.garments, args.partition,
                                 args.time, args.cpus, args.mem, args.max_parallel, extra)
    report: dict[str, object] = {"script": str(script), "tasks": count}
    code = 0
    if args.submit or args.wait:
        job = submit(script)
        report["job_id"] = job
        log.info("slurm: submitted array job %s (%d tasks)", job, count)
        if args.wait:
            wait(job, timeout=args.timeout)
            rows = plan_status(script.parent)
            report["entries"] = rows
            code = 0 if all(r["status"] == "done" for r in rows) else 3
    else:
        report["submit"] = f"sbatch {script}"
    print(json.dumps(report))
    return code


def _cmd_report(args: argparse.Namespace) -> int:
    from .viz.report import write_report

    config = _config(args)
    model = _body_model(config)
    print(json.dumps(write_report(args.out, model, args.frame, args.gif_frames)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clothcap", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True)

    body = sub.add_parser("body", help="body model tools")
    body_sub = body.add_subparsers(dest="body_command", required=True)
    info = body_sub.add_parser("info", help="print a body model's description as JSON")
    info.add_argument("--model", default=None,
                      help="'open' (default) or the path of an SMPL .pkl/.npz")
    _common(info)
    info.set_defaults(func=_cmd_body_info)

    demo = sub.add_parser("demo", help="run the main job on the embedded default")
    demo.add_argument("--out", type=Path, required=True, help="output folder")
    demo.add_argument("--frames", type=int, default=None, help="number of frames")
    demo.add_argument("--points", type=int, default=None, help="scan points per frame")
    demo.add_argument("--force", action="store_true", help="rewrite finished frames")
    _common(demo)
    demo.set_defaults(func=_cmd_demo)

    synth = sub.add_parser("synth", help="write a synthetic clothed 4D sequence")
    synth.add_argument("out", type=Path, help="output folder (a scan folder + ground_truth/)")
    synth.add_argument("--garments", default=None, help="garment configuration name or YAML")
    synth.add_argument("--frames", type=int, default=None)
    synth.add_argument("--points", type=int, default=None, help="scan points per frame")
    synth.add_argument("--seed", type=int, default=None)
    synth.add_argument("--units", choices=["m", "cm", "mm"], default=None)
    synth.add_argument("--motion", default=None, help="what the subject does: capture "
                       "(default), arm_raise, jumping_jack, walk_turn, squat, arms_cross")
    synth.add_argument("--speed", type=float, default=None,
                       help="motion speed factor (default 1.0; 3 is a brisk 60 fps take)")
    synth.add_argument("--fps", type=float, default=None, help="frame rate (default 60)")
    synth.add_argument("--start", type=float, default=None,
                       help="seconds into the motion at frame 0 (a take cut mid-motion)")
    synth.add_argument("--first-pose", default=None, help="the stance the motion starts "
                       "from: a_pose (default), t_pose, arms_down, mid_step")
    synth.add_argument("--skin-like", default=None, metavar="GARMENT",
                       help="colour GARMENT within about 5 RGB levels of the skin, solid")
    synth.add_argument("--skin-tone", type=int, default=None,
                       help="0 (lightest) .. 5 (darkest); default: drawn")
    synth.add_argument("--colour", dest="colours", action="append", default=[],
                       metavar="GARMENT=COLOUR", help="one solid colour for GARMENT: navy, red, "
                       "white, black, grey, green, denim, khaki, beige, yellow, pink, teal")
    synth.add_argument("--cut", dest="cuts", action="append", default=[],
                       help="a cut the configuration does not assume: cap_sleeves, "
                       "three_quarter_sleeves, crop_top, long_shorts, leggings")
    synth.add_argument("--force", action="store_true", help="rewrite finished frames")
    _common(synth)
    synth.set_defaults(func=_cmd_synth)

    imp = sub.add_parser("import", help="write sequence.json for a folder of scans")
    imp.add_argument("dir", type=Path)
    imp.add_argument("--units", choices=["m", "cm", "mm"], default=None,
                     help="units of the files (default: the layout's, else guessed)")
    imp.add_argument("--up-axis", default=None, choices=["+x", "-x", "+y", "-y", "+z", "-z"])
    imp.add_argument("--fps", type=float, default=60.0)
    imp.add_argument("--layout", default="auto", choices=["auto", "generic", "BUFF",
                                                          "4D-DRESS", "X-Humans"])
    imp.set_defaults(func=_cmd_import)

    val = sub.add_parser("validate", help="check a scan folder and its files")
    val.add_argument("dir", type=Path)
    _common(val)
    val.set_defaults(func=_cmd_validate)

    prev = sub.add_parser("preview", help="render one frame to a PNG (front and side)")
    prev.add_argument("dir", type=Path)
    prev.add_argument("--frame", type=int, required=True, help="frame id")
    prev.add_argument("--out", type=Path, required=True, help="PNG path")
    prev.add_argument("--color", choices=["scan", "labels", "parts"], default="scan",
                      help="scan colours, labels (true, or --segmentation's), or the tracked "
                           "parts of --garments over the scan in grey")
    prev.add_argument("--size", type=int, default=512)
    prev.add_argument("--segmentation", type=Path, default=None,
                      help="with --color labels: the output folder of clothcap segment")
    prev.add_argument("--garments", type=Path, default=None,
                      help="with --color parts: the output folder of clothcap track-garments")
    prev.set_defaults(func=_cmd_preview)

    align = sub.add_parser("align", help="single-mesh alignment of a scan sequence")
    align.add_argument("scan_dir", type=Path)
    align.add_argument("--out", type=Path, required=True)
    _frame_flags(align)
    _common(align)
    align.set_defaults(func=_cmd_align)

    segp = sub.add_parser("segment", help="garment segmentation of an aligned sequence")
    segp.add_argument("out", type=Path, help="the output folder of clothcap align")
    segp.add_argument("--garments", required=True,
                      help="garment configuration name (configs/garments) or YAML file")
    _frame_flags(segp)
    _common(segp)
    segp.set_defaults(func=_cmd_segment)

    track = sub.add_parser("track-garments",
                           help="multi-cloth alignment of a segmented sequence (paper 5.3)")
    track.add_argument("out", type=Path, help="the output folder of clothcap align + segment")
    _frame_flags(track)
    _common(track)
    track.set_defaults(func=_cmd_track_garments)

    und = sub.add_parser("undress", help="minimally clothed and undressed shapes, "
                         "displacements (paper 5.4, Eq. 22-23)")
    und.add_argument("out", type=Path, help="the output folder of clothcap track-garments")
    und.add_argument("--mcs-scan", type=Path, default=None,
                     help="a minimally clothed scan of the subject (default: the sequence "
                          "manifest's minimal_scan, else estimated from the sequence)")
    und.add_argument("--mcs-from-sequence", action="store_true",
                     help="estimate the minimally clothed shape from the sequence even if a "
                          "minimally clothed scan is named")
    _frame_flags(und)
    _common(und)
    und.set_defaults(func=_cmd_undress)

    def retarget_flags(parser: argparse.ArgumentParser, poses: bool = True) -> None:
        parser.add_argument("out", type=Path, help="the output folder of clothcap undress")
        if poses:
            parser.add_argument("--poses", default="captured",
                                help="captured, or an npz of poses (global_orient, body_pose, "
                                     "optional transl: the smplx layout)")
        parser.add_argument("--frames", default=None, help="captured frame ids, e.g. 0,5,10")
        parser.add_argument("--name", default=None, help="folder under OUT/retarget/")
        parser.add_argument("--force", action="store_true", help="rewrite finished frames")
        _common(parser)

    ret = sub.add_parser("retarget", help="dress other bodies in the captured garments "
                         "(paper Eq. 24-25)")
    ret.add_argument("--target", default="self",
                     help="self, random:N, a betas .npz or a body mesh in the model topology")
    ret.add_argument("--seed", type=int, default=0, help="for random:N")
    retarget_flags(ret)
    ret.set_defaults(func=_cmd_retarget)

    pop = sub.add_parser("dress-population", help="dress N sampled body shapes (paper "
                         "Fig. 15), with a contact sheet PNG")
    pop.add_argument("--n", type=int, default=50, help="body shapes")
    pop.add_argument("--seed", type=int, default=0)
    retarget_flags(pop, poses=False)
    pop.set_defaults(func=_cmd_dress_population)

    resh = sub.add_parser("reshape", help="the subject made fatter or thinner (paper Fig. 13)")
    resh.add_argument("--beta", action="append", required=True, metavar="K=CHANGE",
                      help="add CHANGE to beta K of the minimally clothed shape (repeatable)")
    retarget_flags(resh)
    resh.set_defaults(func=_cmd_reshape)

    runp = sub.add_parser("run", help="every landed stage over a scan sequence, resumable")
    runp.add_argument("scan_dir", type=Path, nargs="?", help="the scan folder")
    runp.add_argument("--garments", default=None,
                      help="garment configuration name (configs/garments) or YAML file")
    runp.add_argument("--out", type=Path, default=None, help="the output folder")
    runp.add_argument("--mcs-scan", type=Path, default=None,
                      help="a minimally clothed scan of the subject for undress (default: the "
                           "manifest's minimal_scan, else estimated from the sequence)")
    runp.add_argument("--plan", type=Path, default=None,
                      help="a plan.json of clothcap plan / slurm: run one of its entries")
    runp.add_argument("--array-index", type=int, default=None,
                      help="the plan entry to run (default: $SLURM_ARRAY_TASK_ID)")
    _frame_flags(runp)
    _common(runp)
    runp.set_defaults(func=_cmd_run)

    planp = sub.add_parser("plan", help="a job table (ROOT/plan.json) of many sequences")
    _manifest_args(planp)
    planp.set_defaults(func=_cmd_plan)

    slurm = sub.add_parser("slurm", help="plan + sbatch array script, optionally submitted")
    _manifest_args(slurm)
    slurm.add_argument("--partition", default=None)
    slurm.add_argument("--time", default="04:00:00", help="time limit per task (HH:MM:SS)")
    slurm.add_argument("--cpus", type=int, default=2, help="CPUs per task (torch threads)")
    slurm.add_argument("--mem", default=None, help="memory per task, e.g. 8G")
    slurm.add_argument("--max-parallel", type=int, default=None,
                       help="at most this many tasks at once (--array=0-N%%M)")
    slurm.add_argument("--submit", action="store_true", help="sbatch the script")
    slurm.add_argument("--wait", action="store_true",
                       help="submit, wait for every task, report each entry (exit 3 if any "
                       "is incomplete)")
    slurm.add_argument("--timeout", type=float, default=None, help="seconds to --wait at most")
    slurm.add_argument("--config", type=Path, default=None,
                       help="YAML file overriding configs/default.yaml, for every task")
    slurm.add_argument("--set", dest="overrides", action="append", default=[],
                       metavar="SECTION.KEY=VALUE", help="override one config value")
    slurm.add_argument("--device", default=None, help="torch device of the tasks")
    slurm.set_defaults(func=_cmd_slurm)

    rep = sub.add_parser("report", help="an HTML page of a run (OUT/report/index.html)")
    rep.add_argument("out", type=Path, help="the output folder of clothcap run (or align)")
    rep.add_argument("--frame", type=int, default=None,
                     help="the frame shown in 3D (default: the last finished one)")
    rep.add_argument("--gif-frames", type=int, default=40,
                     help="frames of the animation, evenly spaced over the sequence")
    _common(rep)
    rep.set_defaults(func=_cmd_report)

    ev = sub.add_parser("evaluate", help="alignment and segmentation against ground truth")
    ev.add_argument("out", type=Path, help="the output folder of clothcap align")
    ev.add_argument("--truth", type=Path, required=True,
                    help="synthetic sequence folder (or its ground_truth/)")
    _common(ev)
    ev.set_defaults(func=_cmd_evaluate)
    return parser


class Stopped(BaseException):
    """SIGTERM (what Slurm sends at its time limit) as an exception, like SIGINT's
    KeyboardInterrupt: it unwinds the run (atomic writes leave no partial file) to one line."""


def _raise_stopped(signum: int, frame: object) -> None:
    raise Stopped(signum)


def _stopped_line(args: argparse.Namespace, what: str) -> str:
    out = next((getattr(args, k) for k in ("out", "dir", "scan_dir") if getattr(args, k, None)),
               None)
    where = f" in {out}" if out is not None else ""
    return (f"clothcap: stopped by {what}; every frame finished{where} is kept (written "
            "atomically): run the same command again to resume")


def main(argv: list[str] | None = None) -> int:
    import signal
    import threading

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_stopped) if in_main_thread else None
    try:
        return args.func(args)
    except ClothCapError as exc:
        print(f"clothcap: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)   # a second one during the shutdown
        print(_stopped_line(args, "SIGINT (Ctrl-C)"), file=sys.stderr)
        return 128 + signal.SIGINT
    except Stopped:
        print(_stopped_line(args, "SIGTERM"), file=sys.stderr)
        return 128 + signal.SIGTERM
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


if __name__ == "__main__":
    raise SystemExit(main())
