"""Configuration: frozen dataclasses loaded from YAML, unknown keys rejected, dotted overrides.

``load_config()`` reads the packaged ``configs/default.yaml``, then an optional user file that
overrides some of its keys, then ``section.key=value`` overrides (values parsed as YAML).
:mod:`.sections` holds one dataclass per section of the file, :mod:`.ranges` the range of
every numeric setting, :mod:`.loading` the reading and merging, and :mod:`.garments` the
garment configurations. This package's namespace is the configuration's API.
"""

from ..errors import ConfigError
from .garments import (PRIOR_LEVELS, ClassPrior, GarmentConfig, GarmentEntry,
                       garment_config_names, load_garment_config)
from .loading import default_config_path, load_config
from .ranges import RANGE_KINDS, check_ranges
from .sections import (AlignConfig, BodyConfig, Config, DemoConfig, ExportConfig,
                       MultiClothConfig, QualityConfig, RetargetConfig, RuntimeConfig, SegmentConfig,
                       SynthConfig)

__all__ = ["AlignConfig", "BodyConfig", "ClassPrior", "Config", "ConfigError", "DemoConfig",
           "ExportConfig", "GarmentConfig", "GarmentEntry", "MultiClothConfig", "PRIOR_LEVELS", "QualityConfig",
           "RANGE_KINDS", "RetargetConfig", "RuntimeConfig", "SegmentConfig", "SynthConfig",
           "check_ranges", "default_config_path", "garment_config_names", "load_config",
           "load_garment_config"]
