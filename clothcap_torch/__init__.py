"""clothcap_torch: ClothCap (Pons-Moll et al., SIGGRAPH 2017) in PyTorch.

The steps of the pipeline as functions (see the README's Python section)::

    import clothcap_torch as cc
    result = cc.run("scans/", "tshirt_longpants", "out/")   # align ... undress
    result.stages[0].frames_per_second, result.failed
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("clothcap_torch")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+source"

from .body import BodyModel, BodyParams, load_body_model  # noqa: E402
from .config import Config, SynthConfig, load_config, load_garment_config  # noqa: E402
from .errors import ClothCapError  # noqa: E402
from .io.sequence import load_sequence  # noqa: E402
from .pipeline import (RunResult, StageResult, align, retarget, run, segment,  # noqa: E402
                       track_garments, undress)
from .synth import synthesize  # noqa: E402

__all__ = ["BodyModel", "BodyParams", "ClothCapError", "Config", "RunResult", "StageResult",
           "__version__", "align", "load_body_model", "load_config", "load_garment_config",
           "load_sequence", "retarget", "run", "segment", "synthesize", "track_garments",
           "undress", "SynthConfig"]
