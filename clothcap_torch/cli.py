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
  clothcap run SCAN_DIR --garments C --out OUT   align, segment, track-garments and undress,
                                           resumable (OUT/run.json)
  clothcap run --plan ROOT/plan.json [--array-index I]   one entry of a batch plan
  clothcap plan MANIFEST.txt --out ROOT    a job table of many sequences (ROOT/plan.json)
  clothcap slurm MANIFEST.txt --out ROOT   the plan plus an sbatch array script [--submit]
  clothcap report OUT                      an HTML page of a run: metrics, previews, 3D view

Every command takes ``--config FILE``, ``--set section.key=value`` (repeatable), ``--device`` and
``--threads``. Errors of bad input print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from . import commands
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
    parser.add_argument("--chunk", type=int, default=None, metavar="N",
                        help="split each sequence into chunks of N frames, one task each "
                        "(chunk 0 makes the templates; the later ones track with them)")
    parser.add_argument("--overlap", type=int, default=3,
                        help="with --chunk: frames a later chunk tracks before its own "
                        "(default 3)")


def build_parser() -> argparse.ArgumentParser:
    from .config import DemoConfig, SynthConfig, garment_config_names

    shipped = ", ".join(garment_config_names())
    parser = argparse.ArgumentParser(prog="clothcap", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True)

    body = sub.add_parser("body", help="body model tools")
    body_sub = body.add_subparsers(dest="body_command", required=True)
    info = body_sub.add_parser("info", help="print a body model's description as JSON")
    info.add_argument("--model", default=None,
                      help="'open' (default) or the path of an SMPL .pkl/.npz")
    _common(info)
    info.set_defaults(func=commands.cmd_body_info)

    demo = sub.add_parser("demo", help="run the main job on the embedded default")
    demo.add_argument("--out", type=Path, required=True, help="output folder")
    demo.add_argument("--frames", type=int, default=None,
                      help=f"number of frames (default {DemoConfig.frames})")
    demo.add_argument("--points", type=int, default=None,
                      help=f"scan points per frame (default {DemoConfig.points})")
    demo.add_argument("--force", action="store_true", help="rewrite finished frames")
    _common(demo)
    demo.set_defaults(func=commands.cmd_demo)

    synth = sub.add_parser("synth", help="write a synthetic clothed 4D sequence")
    synth.add_argument("out", type=Path, help="output folder (a scan folder + ground_truth/)")
    synth.add_argument("--garments", default=None, help=f"garment configuration: {shipped} or "
                       f"a YAML file (default {SynthConfig.garments})")
    synth.add_argument("--frames", type=int, default=None,
                       help=f"number of frames (default {SynthConfig.frames})")
    synth.add_argument("--points", type=int, default=None,
                       help=f"scan points per frame (default {SynthConfig.points})")
    synth.add_argument("--seed", type=int, default=None,
                       help=f"the subject, its clothes and the scanner's noise "
                       f"(default {SynthConfig.seed})")
    synth.add_argument("--units", choices=["m", "cm", "mm"], default=None,
                       help=f"units of the written scans (default {SynthConfig.units})")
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
                       "three_quarter_sleeves, crop_top, long_shorts, leggings, long_skirt")
    synth.add_argument("--leave-out", dest="leave_out", action="append", default=[],
                       metavar="GARMENT", help="make GARMENT but do not dress the subject in "
                       "it: the same take without it (e.g. hair)")
    synth.add_argument("--pattern", dest="patterns", action="append", default=[],
                       metavar="GARMENT=PATTERN", help="the pattern of GARMENT: solid, stripes, "
                       "print, or waves (a known smooth pattern of the rest-pose position, for "
                       "texture round trips)")
    synth.add_argument("--lighting", default=None, choices=["directional", "flat"],
                       help="directional (default: a moving light), or flat (a point's colour "
                       "is its albedo plus camera noise)")
    synth.add_argument("--force", action="store_true", help="rewrite finished frames")
    _common(synth)
    synth.set_defaults(func=commands.cmd_synth)

    imp = sub.add_parser("import", help="write sequence.json for a folder of scans")
    imp.add_argument("dir", type=Path)
    imp.add_argument("--units", choices=["m", "cm", "mm"], default=None,
                     help="units of the files (default: the layout's, else guessed)")
    imp.add_argument("--up-axis", default=None, choices=["+x", "-x", "+y", "-y", "+z", "-z"])
    imp.add_argument("--fps", type=float, default=60.0)
    imp.add_argument("--layout", default="auto", choices=["auto", "generic", "BUFF",
                                                          "4D-DRESS", "X-Humans"])
    imp.set_defaults(func=commands.cmd_import)

    val = sub.add_parser("validate", help="check a scan folder and its files")
    val.add_argument("dir", type=Path)
    _common(val)
    val.set_defaults(func=commands.cmd_validate)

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
    prev.set_defaults(func=commands.cmd_preview)

    align = sub.add_parser("align", help="single-mesh alignment of a scan sequence")
    align.add_argument("scan_dir", type=Path)
    align.add_argument("--out", type=Path, required=True)
    _frame_flags(align)
    _common(align)
    align.set_defaults(func=commands.cmd_align)

    segp = sub.add_parser("segment", help="garment segmentation of an aligned sequence")
    segp.add_argument("out", type=Path, help="the output folder of clothcap align")
    segp.add_argument("--garments", required=True,
                      help=f"garment configuration: {shipped} or a YAML file")
    segp.add_argument("--mcs-scan", type=Path, default=None,
                      help="a minimally clothed scan of the subject: its shape is the body "
                           "under the cloth (default: the sequence manifest's minimal_scan)")
    _frame_flags(segp)
    _common(segp)
    segp.set_defaults(func=commands.cmd_segment)

    track = sub.add_parser("track-garments",
                           help="multi-cloth alignment of a segmented sequence (paper 5.3)")
    track.add_argument("out", type=Path, help="the output folder of clothcap align + segment")
    _frame_flags(track)
    _common(track)
    track.set_defaults(func=commands.cmd_track_garments)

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
    und.set_defaults(func=commands.cmd_undress)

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
    ret.set_defaults(func=commands.cmd_retarget)

    pop = sub.add_parser("dress-population", help="dress N sampled body shapes (paper "
                         "Fig. 15), with a contact sheet PNG")
    pop.add_argument("--n", type=int, default=50, help="body shapes")
    pop.add_argument("--seed", type=int, default=0)
    retarget_flags(pop, poses=False)
    pop.set_defaults(func=commands.cmd_dress_population)

    resh = sub.add_parser("reshape", help="the subject made fatter or thinner (paper Fig. 13)")
    resh.add_argument("--beta", action="append", required=True, metavar="K=CHANGE",
                      help="add CHANGE to beta K of the minimally clothed shape (repeatable)")
    retarget_flags(resh)
    resh.set_defaults(func=commands.cmd_reshape)

    runp = sub.add_parser("run", help="align, segment, track-garments and undress a scan "
                          "sequence, resumable")
    runp.add_argument("scan_dir", type=Path, nargs="?", help="the scan folder")
    runp.add_argument("--garments", default=None,
                      help=f"garment configuration: {shipped} or a YAML file")
    runp.add_argument("--out", type=Path, default=None, help="the output folder")
    runp.add_argument("--mcs-scan", type=Path, default=None,
                      help="a minimally clothed scan of the subject for segment and undress "
                           "(default: the manifest's minimal_scan; else undress estimates the "
                           "shape from the sequence)")
    runp.add_argument("--plan", type=Path, default=None,
                      help="a plan.json of clothcap plan / slurm: run one of its entries")
    runp.add_argument("--array-index", type=int, default=None,
                      help="the plan entry to run (default: $SLURM_ARRAY_TASK_ID)")
    _frame_flags(runp)
    _common(runp)
    runp.set_defaults(func=commands.cmd_run)

    planp = sub.add_parser("plan", help="a job table (ROOT/plan.json) of many sequences")
    _manifest_args(planp)
    planp.set_defaults(func=commands.cmd_plan)

    stitchp = sub.add_parser("stitch", help="stitch the chunks of a chunked plan's "
                             "sequences into ROOT/NAME (after every chunk is done)")
    stitchp.add_argument("plan", type=Path, help="ROOT/plan.json of clothcap plan --chunk N")
    stitchp.set_defaults(func=commands.cmd_stitch)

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
    slurm.set_defaults(func=commands.cmd_slurm)

    exp = sub.add_parser("export", help="the run as one animated USD and/or glTF file "
                         "(OUT/export/capture.usd, .glb) with baked garment textures")
    exp.add_argument("out", type=Path, help="the output folder of clothcap run")
    exp.add_argument("--format", required=True, metavar="usd|gltf|usd,gltf",
                     help="the file format(s): usd (one UsdGeomMesh per part, time-sampled "
                     "points), gltf (a GLB with morph-target animation)")
    exp.add_argument("--what", default="garments,body",
                     help="comma-separated parts: garments, body (the undressed body, else the "
                     "body model), scan (default: garments,body)")
    exp.add_argument("--frames", default=None, metavar="A:B",
                     help="frame ids A to B inclusive (default: every finished frame)")
    exp.add_argument("--file", type=Path, default=None, metavar="STEM",
                     help="the files' path without extension (default: OUT/export/capture, "
                     "with --target OUT/export/NAME_<body>)")
    exp.add_argument("--target", default=None, metavar="NAME",
                     help="the bodies dressed into OUT/retarget/NAME/ (clothcap retarget, "
                     "dress-population) instead of the capture: one file per body")
    _common(exp)
    exp.set_defaults(func=commands.cmd_export)

    rep = sub.add_parser("report", help="an HTML page of a run (OUT/report/index.html)")
    rep.add_argument("out", type=Path, help="the output folder of clothcap run (or align)")
    rep.add_argument("--frame", type=int, default=None,
                     help="the frame shown in 3D (default: the last finished one)")
    rep.add_argument("--gif-frames", type=int, default=40,
                     help="frames of the animation, evenly spaced over the sequence")
    _common(rep)
    rep.set_defaults(func=commands.cmd_report)

    ev = sub.add_parser("evaluate", help="every finished stage against the ground truth of a "
                        "synthetic sequence, or the segmentation against the scans' own "
                        "label files (4D-DRESS)")
    ev.add_argument("out", type=Path, help="the output folder of clothcap run (or of the "
                    "stages run one by one)")
    against = ev.add_mutually_exclusive_group(required=True)
    against.add_argument("--truth", type=Path,
                         help="synthetic sequence folder (or its ground_truth/)")
    against.add_argument("--labels", action="store_true",
                         help="the segmentation against the per-point label files named in "
                         "the sequence's sequence.json (a 4D-DRESS take imported with its "
                         "Semantic/labels), classes matched by name")
    _common(ev)
    ev.set_defaults(func=commands.cmd_evaluate)
    return parser


class Stopped(BaseException):
    """SIGTERM (what Slurm sends at its time limit) or SIGINT (Ctrl-C) as an exception: it
    unwinds the run (atomic writes leave no partial file) to one line. SIGINT gets this handler
    too instead of Python's KeyboardInterrupt: CPython exits by SIGINT when it believes one went
    unhandled, and CI once saw the status -2 instead of 130 with the exception caught here
    (likely a flag left set by a nested ``PyRun_*`` call); no KeyboardInterrupt, no such exit."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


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
    # our own messages at INFO; the libraries' (matplotlib's font cache, ...) only from WARNING
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    log.setLevel(logging.DEBUG if args.verbose else logging.INFO)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = {}
    if in_main_thread:
        for sig in (signal.SIGTERM, signal.SIGINT):
            # a SIGINT ignored on purpose (nohup, a background job) stays ignored
            if signal.getsignal(sig) is not signal.SIG_IGN:
                previous[sig] = signal.signal(sig, _raise_stopped)
    try:
        return args.func(args)
    except ClothCapError as exc:
        print(f"clothcap: error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Stopped) as exc:
        previous.pop(signal.SIGINT, None)
        signal.signal(signal.SIGINT, signal.SIG_IGN)   # a second one during the shutdown
        signum = exc.signum if isinstance(exc, Stopped) else signal.SIGINT
        what = "SIGINT (Ctrl-C)" if signum == signal.SIGINT else signal.Signals(signum).name
        print(_stopped_line(args, what), file=sys.stderr)
        return 128 + signum
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)


if __name__ == "__main__":
    raise SystemExit(main())
