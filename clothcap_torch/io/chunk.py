"""One chunk of a long sequence split across array tasks (``clothcap plan --chunk N``).

An output folder holding ``chunk.json`` (``data_schema/chunk.schema.json``) runs only the frames
of its window: those it owns (``first``..``last``, the frames it contributes to the stitched
sequence) after ``overlap`` frames before them that it tracks only to settle in. Chunk 0 of a
sequence makes every template as a whole run does (the cloth template A_bar, the appearance
model, the multi-cloth template L_bar, the minimally clothed shape and the captured garments);
every later chunk is *seeded*: it tracks with chunk 0's templates (copied into its folder, the
appearance state read from chunk 0's), so the garments keep one topology and one template
across the sequence. The single-mesh alignment is the exception: chunk 0 tracks it through the
whole sequence, and every later chunk takes its frames' alignments from there, since a frame
posed from no pose can twist an arm by half a radian with no change to its surface
(docs/decisions.md); :mod:`clothcap_torch.chunks` seeds and stitches.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import ClothCapError
from .schema import validate
from .sequence import Sequence
from .writer import write_json

CHUNK_NAME = "chunk.json"


class ChunkError(ClothCapError):
    """A chunk that cannot run: its window or its seed does not fit the sequence."""


@dataclass(frozen=True)
class Chunk:
    """Chunk ``index`` of ``count``: it owns frame ids ``first``..``last`` and tracks from
    ``start`` (``overlap`` frames earlier; ``start == first`` for chunk 0); ``seed`` is the
    output folder of chunk 0 (None for chunk 0 itself) and ``stitched`` the folder the chunks
    are stitched into."""

    index: int
    count: int
    first: int
    last: int
    start: int
    stitched: Path
    seed: Path | None = None

    def record(self) -> dict[str, Any]:
        return {"index": self.index, "count": self.count, "first": self.first,
                "last": self.last, "start": self.start, "stitched": str(self.stitched),
                "seed": None if self.seed is None else str(self.seed)}

    @classmethod
    def of(cls, doc: dict[str, Any]) -> "Chunk":
        return cls(doc["index"], doc["count"], doc["first"], doc["last"], doc["start"],
                   Path(doc["stitched"]), None if doc["seed"] is None else Path(doc["seed"]))


def read_chunk(out: str | Path) -> Chunk | None:
    """The chunk that output folder ``out`` runs, or None (a whole sequence)."""
    path = Path(out) / CHUNK_NAME
    if not path.is_file():
        return None
    doc = json.loads(path.read_text())
    validate(doc, "chunk", str(path))
    return Chunk.of(doc)


def write_chunk(out: str | Path, chunk: Chunk) -> None:
    doc = {"schema_version": "1.0", **chunk.record()}
    validate(doc, "chunk", str(Path(out) / CHUNK_NAME))
    write_json(Path(out) / CHUNK_NAME, doc)


def is_seeded(out: str | Path) -> bool:
    """Whether ``out`` is a later chunk, tracking with chunk 0's templates."""
    chunk = read_chunk(out)
    return chunk is not None and chunk.seed is not None


def windowed(sequence: Sequence, out: str | Path, aligning: bool = False) -> Sequence:
    """``sequence`` with only the frames of the chunk ``out`` runs (all of them when ``out``
    is not a chunk); a window holding no frame of the sequence is an error. With
    ``aligning`` (the single-mesh stage), chunk 0's window is the whole sequence: the single
    mesh is tracked through every frame in one task, and the later chunks take their frames'
    alignments from it."""
    chunk = read_chunk(out)
    if chunk is None:
        return sequence
    last = sequence.frames[-1].frame_id if aligning and chunk.seed is None else chunk.last
    frames = tuple(f for f in sequence.frames if chunk.start <= f.frame_id <= last)
    if not frames or frames[-1].frame_id < chunk.first:
        raise ChunkError(f"{out}: chunk {chunk.index} owns no frame of {sequence.manifest}",
                         expected=f"frames {chunk.first}..{chunk.last}",
                         got=f"frame ids {sequence.frames[0].frame_id}.."
                             f"{sequence.frames[-1].frame_id}",
                         fix="plan the sequence again (clothcap plan --chunk N)")
    return dataclasses.replace(sequence, frames=frames)


__all__ = ["CHUNK_NAME", "Chunk", "ChunkError", "is_seeded", "read_chunk", "windowed",
           "write_chunk"]
