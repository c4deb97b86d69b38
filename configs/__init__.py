"""Configuration files (YAML), installed as the package resource ``clothcap_torch.configs``."""
