"""What each ``clothcap`` command does with its parsed arguments (:mod:`clothcap_torch.cli` parses
them): load the configuration and the body model, call the library, print the result. Each
returns the process's exit status."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from .errors import ClothCapError

log = logging.getLogger("clothcap_torch")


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


def _report(result: dict) -> int:
    """A stage command's result on stdout; exit status 3 when a frame failed."""
    print(json.dumps(result))
    return 0 if not result["failed"] else 3


def cmd_body_info(args: argparse.Namespace) -> int:
    from .body.info import body_info

    extra = [f"body.model={args.model}"] if args.model is not None else []
    model = _body_model(_config(args, extra))
    print(json.dumps(body_info(model), indent=2))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    extra = [f"demo.{key}={value}" for key, value in (("frames", args.frames),
                                                      ("points", args.points))
             if value is not None]
    summary = run_demo(args.out, _config(args, extra), force=args.force)
    log.info("demo: wrote %d frames, skipped %d finished ones, into %s",
             len(summary["frames_written"]), len(summary["frames_skipped"]), args.out)
    print(json.dumps({k: summary[k] for k in ("stages", "frames_written", "frames_skipped")}))
    report = Path(summary["report"]).resolve()
    print(f"report: {report}  ({report.as_uri()})")
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .synth import synthesize

    extra = [f"synth.{key}={value}" for key, value in (
        ("garments", args.garments), ("frames", args.frames), ("points", args.points),
        ("seed", args.seed), ("units", args.units), ("motion", args.motion),
        ("speed", args.speed), ("fps", args.fps), ("start", args.start),
        ("first_pose", args.first_pose), ("skin_like_garment", args.skin_like),
        ("skin_tone", args.skin_tone), ("lighting", args.lighting)) if value is not None]
    extra += [f"synth.{key}={json.dumps(values)}" for key, values in (
        ("cuts", args.cuts), ("garment_colours", args.colours),
        ("garment_patterns", args.patterns), ("leave_out", args.leave_out)) if values]
    config = _config(args, extra)
    config.runtime.apply()
    with tqdm(total=config.synth.frames, desc="synth", unit="frame") as bar:
        summary = synthesize(args.out, config.synth, force=args.force,
                             progress=lambda k: bar.update(1))
    print(json.dumps(summary))
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from .io.sequence import import_folder

    manifest = import_folder(args.dir, units=args.units, fps=args.fps, up_axis=args.up_axis,
                             layout=args.layout)
    print(json.dumps({"manifest": str(Path(args.dir) / "sequence.json"),
                      "frames": len(manifest["frames"]), "units": manifest["units"],
                      "up_axis": manifest["up_axis"], "layout": manifest["source"]["dataset"]}))
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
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


def cmd_preview(args: argparse.Namespace) -> int:
    import numpy as np

    from .io.layout import artifact_path, ground_truth_path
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
            seg = artifact_path(args.segmentation, "segment", "segmentation", args.frame)
            if not seg.is_file():
                raise ClothCapError(f"no segmentation of frame {args.frame} in "
                                    f"{args.segmentation}", fix="run `clothcap segment` first")
            with np.load(seg) as data:
                labels = data["point_labels"].astype(np.int32)
        elif labels is None and seq.ground_truth is not None:
            gt = ground_truth_path(seq.ground_truth, args.frame)
            if gt.is_file():
                with np.load(gt) as data:
                    labels = data["labels"].astype(np.int32)
        if labels is None:
            raise ClothCapError(f"no labels for frame {args.frame} of {args.dir}",
                                fix="use --color scan, or a sequence with labels")
        colours = label_colours(labels)
    elif args.color == "parts":
        from .viz.preview import parts_over_scan, preview_meshes

        meshes, veil = parts_over_scan(scan.points, args.garments, args.frame)
        save_png(args.out, preview_meshes(meshes, veil, size=args.size))
        print(json.dumps({"png": str(args.out), "frame": args.frame,
                          "parts": len(meshes), "points": len(veil[0])}))
        return 0
    else:
        if scan.colors is None:
            raise ClothCapError(f"frame {args.frame} of {args.dir} has no colours",
                                fix="use --color labels")
        colours = scan.colors
    save_png(args.out, preview_image(scan.points, colours, size=args.size))
    print(json.dumps({"png": str(args.out), "frame": args.frame, "points": scan.num_points}))
    return 0


def cmd_align(args: argparse.Namespace) -> int:
    from .stages.align.driver import align_sequence

    config = _config(args)
    model = _body_model(config)
    result = align_sequence(args.scan_dir, args.out, model, config, force=args.force,
                            workers=args.workers, fail_fast=args.fail_fast)
    return _report(result)


def cmd_segment(args: argparse.Namespace) -> int:
    from .stages.segment.driver import segment_sequence
    from .io.layout import stage_manifest

    config = _config(args)
    model = _body_model(config)
    result = segment_sequence(args.out, args.garments, model, config, force=args.force,
                              workers=args.workers, fail_fast=args.fail_fast,
                              mcs_scan=args.mcs_scan)
    if result["flagged"]:
        log.warning("segment: %d frame(s) flagged low-confidence (see %s): %s",
                    len(result["flagged"]), stage_manifest(args.out, "segment"),
                    result["flagged"][:10])
    return _report(result)


def cmd_track_garments(args: argparse.Namespace) -> int:
    from .stages.garments.driver import track_garments_sequence

    config = _config(args)
    model = _body_model(config)
    result = track_garments_sequence(args.out, model, config, force=args.force,
                                     workers=args.workers, fail_fast=args.fail_fast)
    return _report(result)


def cmd_undress(args: argparse.Namespace) -> int:
    from .stages.undress import undress_sequence

    config = _config(args)
    model = _body_model(config)
    result = undress_sequence(args.out, model, config, mcs_scan=args.mcs_scan,
                              from_sequence=args.mcs_from_sequence, force=args.force,
                              workers=args.workers, fail_fast=args.fail_fast)
    return _report(result)


def _frames_arg(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise ClothCapError(f"--frames {text!r}", expected="comma-separated frame ids",
                            fix="e.g. --frames 0,5,10") from exc


def cmd_retarget(args: argparse.Namespace) -> int:
    from .stages.dress import retarget

    config = _config(args)
    model = _body_model(config)
    result = retarget(args.out, model, config, target=args.target, poses=args.poses,
                      name=args.name, seed=args.seed, force=args.force,
                      frames=_frames_arg(args.frames))
    print(json.dumps(result))
    return 0


def cmd_dress_population(args: argparse.Namespace) -> int:
    from .pipeline import dress_population

    config = _config(args)
    model = _body_model(config)
    result = dress_population(args.out, args.n, args.seed, _frames_arg(args.frames), args.name,
                              config, model, force=args.force)
    print(json.dumps(result))
    return 0


def cmd_reshape(args: argparse.Namespace) -> int:
    from .stages.dress import retarget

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
def _evaluate_stage(out: Path, stage: str, evaluate) -> dict:
    """``evaluate()`` of one stage's outputs; a stage with no finished frame, or whose files
    are partly missing (a run stopped or cleaned up midway), is a typed error naming it."""
    from .io.layout import STAGES, stage_manifest

    usage = STAGES[stage].usage
    manifest = stage_manifest(out, stage)
    if not manifest.is_file():
        raise ClothCapError(f"no {stage} outputs in {out} ({manifest} is missing)",
                            fix=f"run `{usage}` first")
    try:
        doc = json.loads(manifest.read_text())
        done = [f for f in doc["frames"] if f["status"] == "done"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ClothCapError(f"{manifest} is not a readable stage manifest",
                            got=f"{type(exc).__name__}: {exc}",
                            fix=f"run `{usage}` again") from exc
    if not done:
        raise ClothCapError(f"stage {stage} of {out} has no finished frame to evaluate",
                            got=f"{len(doc['frames'])} frames, none done",
                            fix=f"run `{usage}` (its frames' errors are in "
                                f"{manifest})")
    try:
        return evaluate()
    except (FileNotFoundError, KeyError, IndexError) as exc:
        raise ClothCapError(f"stage {stage} of {out} is incomplete: it cannot be evaluated",
                            got=f"{type(exc).__name__}: {exc}",
                            fix=f"finish it with `{usage}` (or --force it)"
                            ) from exc


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .body import load_body_model
    from .eval.alignment import evaluate_alignment
    from .eval.garments import evaluate_garments
    from .eval.segmentation import evaluate_segmentation
    from .eval.undress import evaluate_undress
    from .io.layout import stage_manifest
    from .io.writer import write_json
    from .pipeline import STAGES

    config = _config(args)
    config.runtime.apply()
    out, truth = Path(args.out), args.truth
    if args.labels:
        from .eval.segmentation import evaluate_segmentation_labels

        metrics = {"segmentation": _evaluate_stage(out, "segment",
                                                   lambda: evaluate_segmentation_labels(out))}
        write_json(out / "metrics.json", metrics)
        print(json.dumps({"segmentation": metrics["segmentation"]["summary"]}, indent=2))
        return 0
    model = load_body_model(config.body.model, num_betas=config.body.num_betas)
    evaluators = {"align": ("alignment", lambda: evaluate_alignment(out, truth, model)),
                  "segment": ("segmentation", lambda: evaluate_segmentation(out, truth)),
                  "track_garments": ("garments", lambda: evaluate_garments(out, truth, model)),
                  "undress": ("undress", lambda: evaluate_undress(out, truth, model))}
    metrics = {}
    for stage in STAGES:    # the alignment always; a later stage where it has run
        if stage == "align" or stage_manifest(out, stage).is_file():
            name, evaluate = evaluators[stage]
            metrics[name] = _evaluate_stage(out, stage, evaluate)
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


def cmd_run(args: argparse.Namespace) -> int:
    from .batch import plan_entry
    from .pipeline import run

    if args.plan is not None:
        if args.scan_dir is not None or args.garments is not None or args.out is not None:
            raise ClothCapError("clothcap run takes either --plan or SCAN_DIR --garments --out",
                                got="both", fix="drop SCAN_DIR, --garments and --out")
        entry = plan_entry(args.plan, args.array_index)
        scan_dir, garments, out = entry.scan_dir, entry.garments, entry.out
        log.info("run: plan entry %d (%s) -> %s", entry.index, entry.name, out)
        if entry.chunk is not None:
            from .chunks import prepare_chunk

            prepare_chunk(out, entry.chunk, args.force)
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
    lines = result.flag_lines()
    print(f"quality: {len(lines)} of {len(result.frames)} frames flagged"
          + (" (thresholds: the quality section of the configuration)" if lines else ""),
          *lines, sep="\n  ", file=sys.stderr)
    print(json.dumps({"out": str(out), "run": str(result.manifest),
                      "frames": len(result.frames), "failed": result.failed,
                      "flagged": result.flagged,
                      "stages": [s.record() for s in result.stages]}))
    return 0 if result.ok else 3


def cmd_plan(args: argparse.Namespace) -> int:
    from .batch import load_plan, make_plan

    plan = make_plan(args.manifest, args.out, args.garments, args.chunk, args.overlap)
    entries = load_plan(plan)
    report = {"plan": str(plan), "entries": len(entries),
              "run": f"clothcap run --plan {plan} --array-index I  "
                     f"(I in 0..{len(entries) - 1})"}
    if args.chunk is not None:
        later = [e.index for e in entries if e.chunk.seed is not None]
        report["run"] += (f"; the indices from {later[0]} on only once every chunk 0 "
                          f"(0..{later[0] - 1}) is done" if later else "")
        report["stitch"] = f"clothcap stitch {plan}  (once every entry is done)"
    print(json.dumps(report))
    return 0


def cmd_stitch(args: argparse.Namespace) -> int:
    from .batch import stitch_plan

    print(json.dumps({"stitched": stitch_plan(args.plan)}))
    return 0


def cmd_slurm(args: argparse.Namespace) -> int:
    from .batch import plan_status, submit_plan, wait, write_sbatch

    extra = [] if args.config is None else ["--config", str(args.config.resolve())]
    for override in args.overrides:
        extra += ["--set", override]
    if args.device is not None:
        extra += ["--device", args.device]
    script, count = write_sbatch(args.manifest, args.out, args.garments, args.partition,
                                 args.time, args.cpus, args.mem, args.max_parallel, extra,
                                 args.chunk, args.overlap)
    report: dict[str, object] = {"script": str(script), "tasks": count}
    code = 0
    if args.submit or args.wait:
        jobs = submit_plan(script, args.max_parallel)
        report["job_id"], report["jobs"] = jobs[0], jobs
        log.info("slurm: submitted %s (%d tasks)", ", ".join(jobs), count)
        if args.wait:
            wait(jobs[-1], timeout=args.timeout)
            rows = plan_status(script.parent)
            report["entries"] = rows
            code = 0 if all(r["status"] == "done" and r.get("stitched", True)
                            for r in rows) else 3
    else:
        report["submit"] = f"sbatch {script}" if args.chunk is None else \
            "clothcap slurm ... --submit (the chunks after chunk 0 wait for it)"
    print(json.dumps(report))
    return code


def cmd_report(args: argparse.Namespace) -> int:
    from .viz.report import write_report

    config = _config(args)
    model = _body_model(config)
    print(json.dumps(write_report(args.out, model, args.frame, args.gif_frames,
                                  config=config)))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .viz.export import export_run, parse_frames

    config = _config(args)
    model = _body_model(config)
    def listed(text: str) -> tuple[str, ...]:
        return tuple(w.strip() for w in text.split(",") if w.strip())

    print(json.dumps(export_run(args.out, model, config, listed(args.format), listed(args.what),
                                parse_frames(args.frames), args.file, args.target)))
    return 0
