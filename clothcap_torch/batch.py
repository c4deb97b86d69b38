"""Many sequences as a job table: ``clothcap plan``, ``clothcap run --plan``, ``clothcap slurm``.

A manifest is a text file with one sequence per line, ``SCAN_DIR [GARMENTS [NAME]]``
(whitespace separated; ``#`` starts a comment; a relative SCAN_DIR is relative to the manifest's
folder; GARMENTS defaults to ``--garments``; NAME, the output folder under ROOT, to the scan
folder's name). :func:`make_plan` checks every line (the folder is a scan sequence, the garment
configuration exists, names are unique) and writes ``ROOT/plan.json``
(``data_schema/plan.schema.json``). Entry ``I`` of the plan runs the whole pipeline of one
sequence into ``ROOT/NAME``; entries are independent, so they run in parallel as the tasks of a
Slurm array (``SLURM_ARRAY_TASK_ID`` picks the entry), while the frames of one sequence stay in
order within its task. Each output folder is locked by the task writing it.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from .chunks import chunk_folder, chunk_windows, stitch
from .config import load_garment_config
from .errors import ClothCapError
from .io.chunk import Chunk
from .io.schema import validate
from .io.sequence import load_sequence
from .io.writer import atomic_path, write_json

PLAN_NAME = "plan.json"
SCRIPT_NAME = "clothcap_array.sbatch"
STITCH_SCRIPT_NAME = "clothcap_stitch.sbatch"


class PlanError(ClothCapError):
    """A manifest line, a plan file or an array index that cannot be used."""


@dataclass(frozen=True)
class PlanEntry:
    index: int
    name: str
    scan_dir: Path
    garments: str
    out: Path
    chunk: Chunk | None = None     # one chunk of a sequence split across tasks (--chunk N)

    def record(self) -> dict[str, Any]:
        record = {"index": self.index, "name": self.name, "scan_dir": str(self.scan_dir),
                  "garments": self.garments, "out": str(self.out)}
        if self.chunk is not None:
            record["chunk"] = self.chunk.record()
        return record


def read_manifest(path: str | Path, root: str | Path, garments: str | None = None
                  ) -> list[PlanEntry]:
    """The entries of the manifest at ``path``, checked, with outputs under ``root``."""
    path, root = Path(path), Path(root).resolve()
    if not path.is_file():
        raise PlanError(f"no manifest {path}", expected="a text file with one "
                        "'SCAN_DIR [GARMENTS [NAME]]' per line", fix="check the path")
    entries: list[PlanEntry] = []
    names: dict[str, int] = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        where = f"{path}:{number}"
        if len(fields) > 3:
            raise PlanError(f"{where}: too many fields", expected="SCAN_DIR [GARMENTS [NAME]]",
                            got=line.strip())
        scan_dir = Path(fields[0])
        scan_dir = (scan_dir if scan_dir.is_absolute() else path.parent / scan_dir).resolve()
        config = fields[1] if len(fields) > 1 else garments
        if config is None:
            raise PlanError(f"{where}: no garment configuration for {scan_dir}",
                            fix="add it as the second field, or pass --garments")
        try:
            load_garment_config(config)
            load_sequence(scan_dir)
        except ClothCapError as exc:
            raise PlanError(f"{where}: {exc}") from None
        name = fields[2] if len(fields) > 2 else scan_dir.name
        if name in names:
            raise PlanError(f"{where}: the output name {name!r} is also that of line "
                            f"{names[name]}", fix="give one of them a NAME (third field)")
        names[name] = number
        entries.append(PlanEntry(len(entries), name, scan_dir, config, root / name))
    if not entries:
        raise PlanError(f"the manifest {path} lists no sequence",
                        expected="one 'SCAN_DIR [GARMENTS [NAME]]' per line")
    return entries


def chunked(entries: list[PlanEntry], size: int, overlap: int) -> list[PlanEntry]:
    """Each sequence of ``entries`` split into chunks of ``size`` frames (later chunks tracked
    from ``overlap`` frames earlier, :mod:`clothcap_torch.chunks`), into
    ``OUT/chunks/chunk_<k>``: every sequence's chunk 0 first (the tasks that make the
    templates), then the later chunks."""
    first, later = [], []
    for entry in entries:
        ids = [f.frame_id for f in load_sequence(entry.scan_dir).frames]
        windows = chunk_windows(ids, size, overlap)
        seed = chunk_folder(entry.out, 0)
        for k, (start_id, last, start) in enumerate(windows):
            chunk = Chunk(k, len(windows), start_id, last, start, entry.out,
                          seed if k else None)
            (later if k else first).append((entry, chunk))
    return [PlanEntry(i, e.name, e.scan_dir, e.garments, chunk_folder(e.out, c.index), c)
            for i, (e, c) in enumerate(first + later)]


def make_plan(manifest: str | Path, root: str | Path, garments: str | None = None,
              chunk: int | None = None, overlap: int = 3) -> Path:
    """Write ``root/plan.json`` for ``manifest`` and return its path; with ``chunk``, every
    sequence split into chunks of that many frames (:func:`chunked`)."""
    entries = read_manifest(manifest, root, garments)
    if chunk is not None:
        entries = chunked(entries, chunk, overlap)
    doc = {"schema_version": "1.0", "manifest": str(Path(manifest).resolve()),
           "root": str(Path(root).resolve()), "entries": [e.record() for e in entries]}
    validate(doc, "plan", str(Path(root) / PLAN_NAME))
    path = Path(root) / PLAN_NAME
    write_json(path, doc)
    return path


def load_plan(path: str | Path) -> list[PlanEntry]:
    path = Path(path)
    if path.is_dir():
        path = path / PLAN_NAME
    if not path.is_file():
        raise PlanError(f"no plan {path}", fix="write it with `clothcap plan MANIFEST --out ROOT`")
    doc = json.loads(path.read_text())
    validate(doc, "plan", str(path))
    return [PlanEntry(e["index"], e["name"], Path(e["scan_dir"]), e["garments"], Path(e["out"]),
                      Chunk.of(e["chunk"]) if "chunk" in e else None) for e in doc["entries"]]


def array_index(given: int | None) -> int:
    """``given``, else ``SLURM_ARRAY_TASK_ID``; an error when neither is set."""
    if given is not None:
        return given
    value = os.environ.get("SLURM_ARRAY_TASK_ID")
    if value is None:
        raise PlanError("no array index", expected="--array-index I or SLURM_ARRAY_TASK_ID "
                        "in the environment", fix="pass --array-index")
    try:
        return int(value)
    except ValueError:
        raise PlanError("SLURM_ARRAY_TASK_ID is not an integer", got=repr(value)) from None


def plan_entry(plan: str | Path, index: int | None) -> PlanEntry:
    """Entry ``index`` of the plan (None: ``SLURM_ARRAY_TASK_ID``, see :func:`array_index`)."""
    entries = load_plan(plan)
    index = array_index(index)
    if not 0 <= index < len(entries):
        raise PlanError(f"array index {index} is out of range",
                        expected=f"0..{len(entries) - 1} (the plan {plan} has {len(entries)} "
                        "entries)", fix="submit the array as --array=0-"
                        f"{len(entries) - 1}")
    return entries[index]


# ----- Slurm -------------------------------------------------------------------------------
#: what sbatch accepts for the values written into #SBATCH lines (nothing else: a line break
#: in one would add a directive or a command to the script)
_SLURM_PARTITION = re.compile(r"[A-Za-z0-9_.\-]+(,[A-Za-z0-9_.\-]+)*")
_SLURM_TIME = re.compile(r"(\d+-)?\d+(:\d{1,2}){0,2}|\d+-\d+")
_SLURM_MEM = re.compile(r"\d+[KMGT]?")


def _check_sbatch_value(flag: str, value: str, pattern: re.Pattern) -> None:
    if not pattern.fullmatch(str(value)):
        raise PlanError(f"sbatch {flag} {value!r}", expected=f"a value matching "
                        f"{pattern.pattern}", got=repr(value),
                        fix="pass a plain Slurm value (e.g. --partition cpu, --time 04:00:00, "
                            "--mem 8G)")


def sbatch_script(plan: Path, count: int, partition: str | None, time_limit: str, cpus: int,
                  mem: str | None, max_parallel: int | None, extra: list[str],
                  stitch: bool = False) -> str:
    """The sbatch array script that runs entry ``$SLURM_ARRAY_TASK_ID`` of ``plan`` with this
    very Python (its virtual environment), one task per sequence (per chunk: the array then
    covers the chunk-0 tasks, and the later chunks are the same script submitted with
    ``--array`` over their indices, :func:`submit_plan`); with ``stitch``, the one-task job
    that stitches the chunks (``clothcap stitch``)."""
    root = plan.parent
    throttle = f"%{max_parallel}" if max_parallel else ""
    _check_sbatch_value("--time", time_limit, _SLURM_TIME)
    if partition:
        _check_sbatch_value("--partition", partition, _SLURM_PARTITION)
    if mem:
        _check_sbatch_value("--mem", mem, _SLURM_MEM)
    log = str(root / "logs" / ("%j_stitch.out" if stitch else "%A_%a.out"))
    if any(c in log for c in '"\n\r\\'):
        raise PlanError(f"output folder {root!r} cannot be named in an sbatch script",
                        expected="a path without quotes, backslashes or line breaks",
                        fix="choose another --out")
    lines = ["#!/bin/bash", "#SBATCH --job-name=clothcap" + ("_stitch" if stitch else "")]
    if not stitch:
        lines.append(f"#SBATCH --array=0-{count - 1}{throttle}")
    lines += ["#SBATCH --ntasks=1", f"#SBATCH --cpus-per-task={1 if stitch else int(cpus)}",
              f"#SBATCH --time={time_limit}",
              f'#SBATCH --output="{log}"']     # sbatch reads quoted #SBATCH values
    if partition:
        lines.append(f"#SBATCH --partition={partition}")
    if mem:
        lines.append(f"#SBATCH --mem={mem}")
    command = [sys.executable, "-m", "clothcap_torch.cli"] + (
        ["stitch", str(plan)] if stitch else
        ["run", "--plan", str(plan), "--threads", "${SLURM_CPUS_PER_TASK:-1}"] + extra)
    quoted = " ".join(c if c.startswith("${") else shlex.quote(c) for c in command)
    lines += ["set -euo pipefail", f"exec {quoted}", ""]
    return "\n".join(lines)


def _task_groups(entries: list[PlanEntry]) -> tuple[list[int], list[int]]:
    """The plan's indices that run first (whole sequences, chunk 0s) and those that wait for
    them (later chunks)."""
    first = [e.index for e in entries if e.chunk is None or e.chunk.seed is None]
    return first, [e.index for e in entries if e.index not in first]


def write_sbatch(manifest: str | Path, root: str | Path, garments: str | None = None,
                 partition: str | None = None, time_limit: str = "04:00:00", cpus: int = 2,
                 mem: str | None = None, max_parallel: int | None = None,
                 extra: list[str] | None = None, chunk: int | None = None, overlap: int = 3
                 ) -> tuple[Path, int]:
    """Plan ``manifest`` into ``root`` (with ``chunk``, split into chunks) and write the array
    script beside the plan (and, for a chunked plan, the stitch job's); returns the script's
    path and the number of tasks."""
    plan = make_plan(manifest, root, garments, chunk, overlap)
    entries = load_plan(plan)
    first, later = _task_groups(entries)
    (Path(root) / "logs").mkdir(parents=True, exist_ok=True)
    scripts = {SCRIPT_NAME: False, STITCH_SCRIPT_NAME: True} if chunk is not None \
        else {SCRIPT_NAME: False}
    for name, stitches in scripts.items():
        with atomic_path(Path(root) / name) as tmp:
            tmp.write_text(sbatch_script(plan.resolve(), len(first), partition, time_limit,
                                         cpus, mem, max_parallel, extra or [], stitches))
            tmp.chmod(0o755)
    return Path(root) / SCRIPT_NAME, len(entries)


def _slurm_command(name: str) -> str:
    found = shutil.which(name)
    if found is None:
        raise PlanError(f"`{name}` is not on PATH", expected="a machine with a Slurm client",
                        fix="run on a login node, or submit the script yourself later")
    return found


def submit(script: Path, *flags: str) -> str:
    """``sbatch --parsable [flags] script``: the job's id."""
    done = subprocess.run([_slurm_command("sbatch"), "--parsable", *flags, str(script)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise PlanError(f"sbatch refused {script}", got=done.stderr.strip()[:300],
                        fix="check the partition, time and resources flags")
    return done.stdout.strip().split(";")[0]


def submit_plan(script: Path, max_parallel: int | None = None) -> list[str]:
    """Submit the plan beside ``script``: its array; for a chunked plan, then the later
    chunks as a second array that starts once the first has succeeded
    (``--dependency=afterok``) and the stitch job after them. Returns the job ids in order
    (the last is the one to wait for)."""
    entries = load_plan(script.parent / PLAN_NAME)
    first, later = _task_groups(entries)
    jobs = [submit(script)]
    if not any(e.chunk is not None for e in entries):
        return jobs
    after = ["--kill-on-invalid-dep=yes"]     # a failed task cancels what waits on it
    if later:
        throttle = f"%{max_parallel}" if max_parallel else ""
        jobs.append(submit(script, f"--array={later[0]}-{later[-1]}{throttle}",
                           f"--dependency=afterok:{jobs[-1]}", *after))
    jobs.append(submit(script.parent / STITCH_SCRIPT_NAME, f"--dependency=afterok:{jobs[-1]}",
                       *after))
    return jobs


def stitch_plan(plan: str | Path) -> list[dict[str, Any]]:
    """Stitch every chunked sequence of ``plan`` (:func:`clothcap_torch.chunks.stitch`)."""
    by_sequence: dict[Path, list[PlanEntry]] = {}
    for entry in load_plan(plan):
        if entry.chunk is not None:
            by_sequence.setdefault(entry.chunk.stitched, []).append(entry)
    if not by_sequence:
        raise PlanError(f"the plan {plan} has no chunks to stitch",
                        fix="plan with --chunk N")
    for group in by_sequence.values():
        for entry in group:
            if not (entry.out / "run.json").is_file():
                raise PlanError(f"chunk {entry.chunk.index} of {entry.name}: {entry.out} has "
                                "not run", fix=f"clothcap run --plan {plan} --array-index "
                                f"{entry.index}, then stitch")
    return [stitch([e.out for e in sorted(group, key=lambda e: e.chunk.index)])
            for group in by_sequence.values()]


def wait(job_id: str, poll: float = 1.0, timeout: float | None = None) -> None:
    """Until the job leaves the queue (``squeue``; faster than ``sbatch --wait``, whose poll
    interval doubles)."""
    squeue = _slurm_command("squeue")
    end = None if timeout is None else time.monotonic() + timeout
    while True:
        listed = subprocess.run([squeue, "-h", "-j", job_id, "-o", "%i"], capture_output=True,
                                text=True)
        if listed.returncode == 0 and not listed.stdout.strip():
            return
        if end is not None and time.monotonic() > end:
            raise PlanError(f"Slurm job {job_id} still runs after {timeout:.0f} s",
                            fix="look at squeue, or wait longer (--timeout)")
        time.sleep(poll)


def plan_status(plan: str | Path) -> list[dict[str, Any]]:
    """Per entry: its output folder's ``run.json`` outcome (missing when it never ran); a
    chunk's row also says whether its sequence has been stitched."""
    rows = []
    for entry in load_plan(plan):
        manifest = entry.out / "run.json"
        rows_extra: dict[str, Any] = {}
        window = None
        if entry.chunk is not None:   # its own frames (chunk 0 aligns the whole sequence)
            window = (entry.chunk.start, entry.chunk.last)
            whole = entry.chunk.stitched / "run.json"
            rows_extra = {"chunk": entry.chunk.index, "stitched": whole.is_file()
                          and "chunks" in json.loads(whole.read_text())}
            entry = replace(entry, chunk=None)   # the row: the entry's own fields
        if not manifest.is_file():
            rows.append({**entry.record(), **rows_extra, "status": "missing"})
            continue
        frames = [f for f in json.loads(manifest.read_text())["frames"]
                  if window is None or window[0] <= f["frame_id"] <= window[1]]
        states = [f["status"] for f in frames]
        rows.append({**entry.record(), **rows_extra, "frames": len(frames),
                     "done": states.count("done"),
                     "failed": states.count("failed"), "pending": states.count("pending"),
                     "status": "done" if states.count("done") == len(frames) else "incomplete"})
    return rows


__all__ = ["PlanEntry", "PlanError", "array_index", "load_plan", "make_plan", "plan_entry",
           "plan_status", "read_manifest", "stitch_plan", "submit", "submit_plan", "wait",
           "write_sbatch"]
