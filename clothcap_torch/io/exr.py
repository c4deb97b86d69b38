"""Float images as OpenEXR files (the OpenEXR 3.x Python API).

Displacement maps are scanline float32 images with channels ``X``, ``Y``, ``Z`` (metres, the
rest pose's axes) and string attributes saying what they hold. OpenEXR writes non-contiguous
arrays wrongly without an error, and takes only float16, float32 and uint32 pixels, so every
channel is made a contiguous float32 array here. Writes are atomic.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np

from ..errors import ClothCapError
from .writer import atomic_path

CHANNELS = ("X", "Y", "Z")


class ExrError(ClothCapError):
    """An EXR file cannot be read as the map it should be."""


def write_vector_map(path: str | os.PathLike, image: np.ndarray,
                     attributes: dict[str, str] | None = None) -> None:
    """An (H, W, 3) image as channels X, Y, Z (float32, ZIP compression)."""
    import OpenEXR

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ExrError(f"a vector map for {path}", expected="(H, W, 3)",
                       got=str(image.shape))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update({k: str(v) for k, v in (attributes or {}).items()})
    channels = {name: np.ascontiguousarray(image[..., i], dtype=np.float32)
                for i, name in enumerate(CHANNELS)}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels) as handle:
            try:
                handle.write(str(tmp))
            except RuntimeError as exc:   # the binding's way of saying what errno says
                code = errno.ENOSPC if "No space left" in str(exc) else errno.EIO
                raise OSError(code, str(exc)) from exc


def read_vector_map(path: str | os.PathLike) -> tuple[np.ndarray, dict[str, str]]:
    """The (H, W, 3) float32 image of :func:`write_vector_map` and its string attributes."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise ExrError(f"displacement map {path} does not exist",
                       fix="run `clothcap undress` to write the maps")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as handle:
            channels = handle.channels()
            header = handle.header()
            missing = [c for c in CHANNELS if c not in channels]
            if missing:
                raise ExrError(f"{path} lacks channels {missing}", expected=str(CHANNELS),
                               got=str(sorted(channels)))
            image = np.stack([np.asarray(channels[c].pixels, np.float32) for c in CHANNELS],
                             axis=-1)
            attributes = {k: str(v) for k, v in header.items()
                          if k not in ("channels", "compression", "dataWindow", "displayWindow",
                                       "lineOrder", "pixelAspectRatio", "screenWindowCenter",
                                       "screenWindowWidth", "type")}
    except ExrError:
        raise
    except Exception as exc:   # the OpenEXR binding raises plain RuntimeError/OSError
        raise ExrError(f"{path} cannot be read as an EXR image",
                       got=f"{type(exc).__name__}: {exc}",
                       fix="rerun `clothcap undress --force`") from exc
    return image, attributes


__all__ = ["ExrError", "read_vector_map", "write_vector_map"]
