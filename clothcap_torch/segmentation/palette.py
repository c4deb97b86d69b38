"""The colours of segment labels in previews and label-coloured meshes."""

from __future__ import annotations

import numpy as np

#: colours of labels 0.. (skin grey, then garments), and of ignored points (-1)
LABEL_COLOURS = np.array([[150, 150, 150], [200, 60, 60], [60, 160, 70], [60, 90, 200],
                          [220, 170, 40], [160, 70, 190], [40, 180, 190]], dtype=np.uint8)
IGNORE_COLOUR = np.array([255, 0, 255], dtype=np.uint8)


def label_colours(labels: np.ndarray) -> np.ndarray:
    out = LABEL_COLOURS[np.clip(labels, 0, None) % len(LABEL_COLOURS)]
    out[labels < 0] = IGNORE_COLOUR
    return out


__all__ = ["IGNORE_COLOUR", "LABEL_COLOURS", "label_colours"]
