"""The differentiable body model: LBS functions, the model, its parameters, loaders, parts."""

from .loaders import load_body_model, open_model_path, read_body_model
from .model import BodyModel, BodyModelData, BodyOutput
from .params import BodyParams
from .parts import PART_NAMES
from .priors import GaussianPrior

__all__ = ["BodyModel", "BodyModelData", "BodyOutput", "BodyParams", "GaussianPrior",
           "PART_NAMES", "load_body_model", "open_model_path", "read_body_model"]
