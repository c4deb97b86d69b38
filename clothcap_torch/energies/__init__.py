"""Energy terms of the paper as small pure torch functions (one value per call)."""
