"""JSON Schemas, installed as the package resource ``clothcap_torch.data_schema``."""
