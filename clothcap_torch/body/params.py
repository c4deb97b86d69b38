"""Body parameters (shape beta, pose theta, translation) and their npz round trip."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import BodyModelFileError, ParameterShapeError

_KEYS = ("betas", "pose", "transl")


@dataclass
class BodyParams:
    """Parameters of a batch of bodies.

    Attributes:
        betas: ``(B, S)`` shape coefficients.
        pose: ``(B, 3 K)`` axis-angle, radians, root first.
        transl: ``(B, 3)`` metres.
    """

    betas: torch.Tensor
    pose: torch.Tensor
    transl: torch.Tensor

    def __post_init__(self) -> None:
        for key in _KEYS:
            value = getattr(self, key)
            if not torch.is_tensor(value) or value.ndim != 2:
                raise ParameterShapeError(f"BodyParams.{key}", expected="a 2-D tensor (B, n)",
                                          got=getattr(value, "shape", type(value).__name__))
        batch = {getattr(self, key).shape[0] for key in _KEYS}
        if len(batch) != 1 or self.transl.shape[1] != 3 or self.pose.shape[1] % 3:
            raise ParameterShapeError(
                "BodyParams", expected="betas (B, S), pose (B, 3K), transl (B, 3)",
                got=", ".join(f"{k} {tuple(getattr(self, k).shape)}" for k in _KEYS))

    @classmethod
    def zeros(cls, batch: int, num_betas: int, num_joints: int,
              dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
              ) -> "BodyParams":
        z = lambda n: torch.zeros(batch, n, dtype=dtype, device=device)  # noqa: E731
        return cls(betas=z(num_betas), pose=z(3 * num_joints), transl=z(3))

    def to(self, device: torch.device | str | None = None,
           dtype: torch.dtype | None = None) -> "BodyParams":
        return BodyParams(*(getattr(self, k).to(device=device, dtype=dtype) for k in _KEYS))

    def detach(self) -> "BodyParams":
        return BodyParams(*(getattr(self, k).detach() for k in _KEYS))

    def save(self, path: str | os.PathLike) -> None:
        """Write an npz with keys betas, pose, transl (float32), atomically."""
        from ..io.writer import write_npz

        write_npz(path, **{k: getattr(self, k).detach().cpu().numpy().astype(np.float32)
                           for k in _KEYS})

    @classmethod
    def load(cls, path: str | os.PathLike, dtype: torch.dtype = torch.float32,
             device: torch.device | str = "cpu") -> "BodyParams":
        path = Path(path)
        if not path.is_file():
            raise BodyModelFileError(f"body parameter file {path} does not exist",
                                     fix="check the path")
        with np.load(path) as data:
            missing = [k for k in _KEYS if k not in data]
            if missing:
                raise BodyModelFileError(f"body parameter file {path}",
                                         expected=f"keys {list(_KEYS)}",
                                         got=f"keys {sorted(data.files)}")
            arrays = {k: np.atleast_2d(data[k]) for k in _KEYS}
        return cls(**{k: torch.as_tensor(v, dtype=dtype, device=device)
                      for k, v in arrays.items()})
