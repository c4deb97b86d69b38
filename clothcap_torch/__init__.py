"""clothcap_torch: ClothCap (Pons-Moll et al., SIGGRAPH 2017) in PyTorch."""

from importlib.metadata import PackageNotFoundError, version

from .body import BodyModel, BodyParams, load_body_model
from .errors import ClothCapError

try:
    __version__ = version("clothcap_torch")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+source"

__all__ = ["BodyModel", "BodyParams", "ClothCapError", "load_body_model", "__version__"]
