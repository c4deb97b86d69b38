"""The ``clothcap`` command line.

Commands:
  clothcap body info [--model open|PATH]   describe a body model as JSON
  clothcap demo --out DIR                  the main job on the embedded default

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


def _config(args: argparse.Namespace, extra: list[str] | None = None):
    from .config import load_config

    overrides = list(args.overrides)
    if args.device is not None:
        overrides.append(f"runtime.device={args.device}")
    if args.threads is not None:
        overrides.append(f"runtime.threads={args.threads}")
    overrides += extra or []
    return load_config(args.config, overrides)


def _cmd_body_info(args: argparse.Namespace) -> int:
    from .body import load_body_model
    from .body.info import body_info

    extra = [f"body.model={args.model}"] if args.model is not None else []
    config = _config(args, extra)
    device = config.runtime.apply()
    model = load_body_model(config.body.model, num_betas=config.body.num_betas,
                            dtype=config.runtime.torch_dtype, device=device)
    print(json.dumps(body_info(model), indent=2))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    extra = [f"demo.frames={args.frames}"] if args.frames is not None else []
    summary = run_demo(args.out, _config(args, extra), force=args.force)
    log.info("demo: wrote %d frames, skipped %d finished ones, into %s",
             len(summary["frames_written"]), len(summary["frames_skipped"]), args.out)
    print(json.dumps({k: summary[k] for k in ("stages", "frames_written", "frames_skipped")}))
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
    demo.add_argument("--force", action="store_true", help="rewrite finished frames")
    _common(demo)
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except ClothCapError as exc:
        print(f"clothcap: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
