"""A long sequence split across array tasks: the chunks' frame windows, seeding a later chunk
with chunk 0's templates, and stitching the chunks into one output folder
(``clothcap plan --chunk N``, ``clothcap stitch``; issue 22).

Chunk 0 tracks the single mesh through the whole sequence and runs the rest of the pipeline
on the first N frames, making every template; chunk k > 0 owns the next N frames and tracks them
from ``overlap`` frames before, with copies of chunk 0's templates and of its frames'
alignments (:mod:`clothcap_torch.io.chunk`). So the chunks after the first run in parallel once
chunk 0 is done, every garment keeps chunk 0's topology and template, the garments of every
chunk follow one continuous single-mesh track, and the stitched folder ``ROOT/NAME`` looks like the output of one ``clothcap run``
over the whole sequence (the report, ``clothcap evaluate`` and the exports read it as such), its
``run.json`` listing the chunks and, per seam, how far the two chunks' fits of the last frame
they share lie apart.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from .io.chunk import Chunk, ChunkError, read_chunk, write_chunk
from .io.layout import FRAME, STAGES, frame_name, stage_manifest
from .io.schema import validate
from .io.writer import atomic_path, output_lock, write_json

#: The stages a chunk runs, whose outputs are stitched.
PIPELINE = ("align", "segment", "track_garments", "undress")
CHUNKS_FOLDER = "chunks"


def chunk_windows(frame_ids: list[int], size: int, overlap: int) -> list[tuple[int, int, int]]:
    """``(first, last, start)`` frame ids of each chunk of ``size`` frames of ``frame_ids``,
    each later chunk tracking from ``overlap`` frames before its first."""
    if size < 1 or overlap < 0:
        raise ChunkError("a chunk plan needs --chunk N >= 1 and --overlap >= 0",
                         got=f"--chunk {size} --overlap {overlap}")
    if overlap >= size:
        raise ChunkError("the overlap must be shorter than a chunk",
                         got=f"--chunk {size} --overlap {overlap}",
                         fix="a few frames of overlap are enough (the default, 3)")
    return [(frame_ids[i], frame_ids[min(i + size, len(frame_ids)) - 1],
             frame_ids[max(i - overlap, 0)]) for i in range(0, len(frame_ids), size)]


def chunk_folder(stitched: Path, index: int) -> Path:
    return stitched / CHUNKS_FOLDER / f"chunk_{index:03d}"


def _globs(pattern: str, frame_id: int | None = None) -> str:
    """An artifact's path pattern as a glob (its frame given, every other field ``*``)."""
    if frame_id is not None:
        pattern = pattern.replace(FRAME, frame_name(frame_id))
    out, depth = [], 0
    for ch in pattern:
        if ch == "{":
            depth += 1
            out.append("*")
        elif ch == "}":
            depth -= 1
        elif depth == 0:
            out.append(ch)
    return "".join(out)


def _artifacts(per_frame: bool) -> list[str]:
    """The path patterns of the pipeline's sequence-wide (templates) or per-frame artifacts."""
    return [a["path"] for stage in PIPELINE for a in STAGES[stage].artifacts.values()
            if ("{frame" in a["path"]) == per_frame]


def _template_globs() -> list[str]:
    """Chunk 0's sequence-wide files that every chunk shares (the appearance state aside:
    it changes with every frame)."""
    return [_globs(p) for p in _artifacts(per_frame=False) if not p.endswith("state.npz")]


def _place(source: Path, target: Path) -> None:
    """``target`` becomes a hard link to ``source`` (a copy across file systems), atomically."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(target) as tmp:
        try:
            os.link(source, tmp)
        except OSError:
            shutil.copyfile(source, tmp)


def _matching(root: Path, globs: list[str]) -> list[Path]:
    """The files under ``root`` that the globs match, in order."""
    return [path for pattern in globs for path in sorted(root.glob(pattern))]


def _statuses(out: Path) -> dict[int, str]:
    """Frame id -> status in ``out``'s ``run.json``; an error when the run never wrote one."""
    manifest = out / "run.json"
    if not manifest.is_file():
        raise ChunkError(f"{out} has not run", expected=f"{manifest}",
                         fix="run its plan entry first (clothcap run --plan ...)")
    return {f["frame_id"]: f["status"] for f in json.loads(manifest.read_text())["frames"]}


def _copy_checked(seed: Path, out: Path, paths: list[Path], force: bool) -> list[str]:
    """Copy ``paths`` (files under ``seed``) to the same places under ``out`` where missing
    (all of them with ``force``); returns those already there with other contents."""
    changed = []
    for path in paths:
        target = out / path.relative_to(seed)
        if force or not target.is_file():
            _place(path, target)
        elif target.read_bytes() != path.read_bytes():
            changed.append(target.relative_to(out).as_posix())
    return changed


def prepare_chunk(out: Path, chunk: Chunk, force: bool = False) -> None:
    """Write ``out/chunk.json`` and, for a later chunk, copy into ``out`` chunk 0's templates
    and the single-mesh alignments of the chunk's frames, with their manifest (chunk 0 tracks
    the single mesh through the whole sequence). Chunk 0 must have finished: its own frames
    and the alignments of this chunk's. A folder made for another chunk is refused, and so is
    one whose copies differ from chunk 0's (chunk 0 was run again since) unless ``force``,
    which copies them again (the later stages' ``force`` then redoes the chunk's frames)."""
    existing = read_chunk(out)
    if existing is not None and existing != chunk:
        raise ChunkError(f"{out} holds chunk {existing.index} of another plan",
                         expected=str(chunk.record()), got=str(existing.record()),
                         fix="plan into another --out, or remove the folder")
    if chunk.seed is not None:
        first = read_chunk(chunk.seed)
        own = {i: s for i, s in _statuses(chunk.seed).items()
               if first is not None and first.first <= i <= first.last}
        align = json.loads(stage_manifest(chunk.seed, "align").read_text())
        window = {f["frame_id"]: f for f in align["frames"]
                  if chunk.start <= f["frame_id"] <= chunk.last}
        pending = [i for i, s in own.items() if s == "pending"] + \
            [i for i, f in window.items() if f["status"] == "pending"]
        if pending or not own or next(iter(own.values())) != "done":
            raise ChunkError(f"chunk {chunk.index} needs chunk 0 finished",
                             expected=f"its frames and the alignments of frames "
                                      f"{chunk.start}..{chunk.last} done in {chunk.seed}",
                             got=f"pending frames {pending[:8]}" if pending
                             else "its template frame not done",
                             fix="run chunk 0 first (clothcap slurm submits the later chunks "
                                 "with --dependency=afterok on it)")
        out.mkdir(parents=True, exist_ok=True)
        paths = _matching(chunk.seed, _template_globs()) + _matching(chunk.seed, [
            _globs(pattern, frame_id) for frame_id in window
            for pattern in _artifacts(per_frame=True)
            if pattern.startswith(("alignment/", "body/"))])
        changed = _copy_checked(chunk.seed, out, paths, force)
        if changed:
            raise ChunkError(f"{out}: chunk 0's templates or alignments changed since this "
                             "chunk ran", got=", ".join(changed[:4]),
                             fix="run this chunk again with --force")
        manifest = stage_manifest(out, "align")
        if force or not manifest.is_file():
            doc = {**align, "frames": list(window.values())}
            validate(doc, "run", str(manifest))
            write_json(manifest, doc)
    write_chunk(out, chunk)


def _mean_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a.astype(np.float64) - b.astype(np.float64), axis=1).mean()
                 * 1e3)


def seam(before: Path, after: Path, frame_id: int) -> dict[str, Any]:
    """How far two chunks' fits of shared frame ``frame_id`` lie apart: the single mesh's,
    each garment's and the undressed shape's mean vertex distance (mm)."""
    def arrays(out: Path, stage: str, name: str) -> dict[str, np.ndarray]:
        path = out / STAGES[stage].artifacts[name]["path"].format(frame=frame_id)
        with np.load(path) as data:
            return {k: data[k] for k in data}

    a, b = arrays(before, "align", "alignment"), arrays(after, "align", "alignment")
    record: dict[str, Any] = {"frame_id": frame_id,
                              "alignment_mm": _mean_mm(a["vertices"], b["vertices"])}
    a, b = (arrays(before, "track_garments", "garments"),
            arrays(after, "track_garments", "garments"))
    record["garments_mm"] = {k.split("__")[0]: _mean_mm(a[k], b[k]) for k in a
                             if k.endswith("__vertices")}
    a, b = arrays(before, "undress", "undressed"), arrays(after, "undress", "undressed")
    record["undressed_mm"] = _mean_mm(a["undressed"], b["undressed"])
    return record


def _merged(docs: list[dict[str, Any]], owners: list[Chunk]) -> dict[str, Any]:
    """Chunk 0's manifest ``docs[0]`` with every frame's entry from the chunk owning it."""
    frames = [f for doc, chunk in zip(docs, owners) for f in doc["frames"]
              if chunk.first <= f["frame_id"] <= chunk.last]
    return {**docs[0], "frames": frames}


def stitch(folders: list[Path]) -> dict[str, Any]:
    """Stitch the finished chunks in ``folders`` (chunk 0 first) into their ``stitched``
    folder: chunk 0's templates, every frame's files from the chunk owning it, the stages'
    and the pipeline's ``run.json`` merged, with the chunks and their seams. Returns the
    stitched ``run.json``'s ``chunks``."""
    chunks = [read_chunk(f) for f in folders]
    if any(c is None for c in chunks) or [c.index for c in chunks] != list(range(len(chunks))) \
            or chunks[0].count != len(chunks):
        raise ChunkError("stitching needs every chunk of a sequence, chunk 0 first",
                         got=", ".join(str(f) for f in folders))
    pending = {str(f): [i for i, s in _statuses(f).items() if s == "pending"
                        and c.first <= i <= c.last] for f, c in zip(folders, chunks)}
    if any(pending.values()):
        raise ChunkError("a chunk has frames not run", got=str(
            {k: v for k, v in pending.items() if v})[:300],
            fix="rerun those plan entries (clothcap run --plan ... --array-index I)")
    stitched = chunks[0].stitched
    with output_lock(stitched):
        _copy_checked(folders[0], stitched, _matching(folders[0], _template_globs()), True)
        state = _globs(STAGES["segment"].artifacts["state"]["path"])
        _copy_checked(folders[-1], stitched, _matching(folders[-1], [state]), True)
        frame_globs = _artifacts(per_frame=True)
        for folder, chunk in zip(folders, chunks):
            ids = [f["frame_id"] for f in json.loads((folder / "run.json").read_text())
                   ["frames"] if chunk.first <= f["frame_id"] <= chunk.last]
            _copy_checked(folder, stitched, _matching(folder, [
                _globs(p, frame_id) for frame_id in ids for p in frame_globs]), True)
        for stage in PIPELINE:
            docs = [json.loads(stage_manifest(f, stage).read_text()) for f in folders]
            doc = _merged(docs, chunks)
            validate(doc, "run", str(stage_manifest(stitched, stage)))
            write_json(stage_manifest(stitched, stage), doc)
        records = []
        for k, (folder, chunk) in enumerate(zip(folders, chunks)):
            record = {"index": chunk.index, "first": chunk.first, "last": chunk.last,
                      "start": chunk.start, "out": str(folder)}
            if k > 0 and chunk.start < chunk.first:
                shared = [f["frame_id"] for f in json.loads((folder / "run.json").read_text())
                          ["frames"] if f["frame_id"] < chunk.first and f["status"] == "done"]
                if shared:
                    record["seam"] = seam(folders[k - 1], folder, shared[-1])
            records.append(record)
        docs = [json.loads((f / "run.json").read_text()) for f in folders]
        doc = _merged(docs, chunks)
        doc["quality"] = {"flagged": [f["frame_id"] for f in doc["frames"] if f.get("flags")]}
        doc["pipeline"] = {**docs[0]["pipeline"], "seconds": round(sum(
            d["pipeline"]["seconds"] for d in docs), 3)}
        doc["chunks"] = records
        validate(doc, "run", str(stitched / "run.json"))
        write_json(stitched / "run.json", doc)
    return {"stitched": str(stitched), "chunks": records}


__all__ = ["chunk_folder", "chunk_windows", "prepare_chunk", "seam", "stitch"]
