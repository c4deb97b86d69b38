#!/usr/bin/env python
"""Benchmarks of clothcap_torch's hot paths; prints a table and saves JSON.

Each row is the median over repeats of one operation; every ratio is against a baseline measured
in the same run (absolute times on shared machines are noisy).

Rows so far (the body model):
  * forward (betas, pose, transl -> vertices) of the open model, B = 1 and B = 16, float32,
    with denormal flushing (the default) and without it (the baseline the flag fixes);
  * forward + backward (gradients w.r.t. all parameters, as in an LBFGS step);
  * unposing (Eq. 8) of a posed free-form mesh.

Usage: python scripts/benchmark.py [--repeats 20] [--threads 1] [--json benchmark_results.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from clothcap_torch import __version__
from clothcap_torch.body import load_body_model


def _median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def body_model_rows(repeats: int) -> list[dict]:
    model = load_body_model("open")
    rows = []
    for batch in (1, 16):
        gen = torch.Generator().manual_seed(0)
        betas = torch.randn(batch, model.num_betas, generator=gen)
        pose = 0.3 * torch.randn(batch, 72, generator=gen)
        transl = torch.zeros(batch, 3)

        def forward():
            with torch.no_grad():
                model(betas, pose, transl)

        def forward_backward():
            params = [t.clone().requires_grad_() for t in (betas, pose, transl)]
            model(*params).vertices.square().sum().backward()

        def unpose():
            with torch.no_grad():
                posed = model(betas, pose, transl).vertices
                model.unpose(posed, betas, pose, transl)

        # the baseline of the denormal rows: flushing off
        torch.set_flush_denormal(False)
        no_flush = _median_seconds(forward_backward, repeats)
        torch.set_flush_denormal(True)
        fwd = _median_seconds(forward, repeats)
        fb = _median_seconds(forward_backward, repeats)
        unp = _median_seconds(unpose, repeats)
        rows += [
            {"case": f"forward B={batch}", "seconds": fwd, "baseline": "forward+backward",
             "ratio": fwd / fb},
            {"case": f"forward+backward B={batch}", "seconds": fb,
             "baseline": "same, denormals not flushed", "ratio": fb / no_flush},
            {"case": f"forward+backward B={batch}, denormals not flushed", "seconds": no_flush,
             "baseline": "-", "ratio": 1.0},
            {"case": f"pose + unpose (Eq. 8) B={batch}", "seconds": unp, "baseline": "forward",
             "ratio": unp / fwd},
        ]
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=Path("benchmark_results.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = body_model_rows(args.repeats)
    width = max(len(r["case"]) for r in rows)
    print(f"{'case':<{width}}  {'median s':>10}  {'ratio':>7}  baseline")
    for r in rows:
        print(f"{r['case']:<{width}}  {r['seconds']:>10.5f}  {r['ratio']:>7.3f}  {r['baseline']}")
    result = {"clothcap_torch": __version__, "torch": torch.__version__,
              "threads": args.threads, "repeats": args.repeats,
              "machine": platform.machine(), "processor": platform.processor(), "rows": rows}
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"saved {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
