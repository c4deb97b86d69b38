"""Pictures of scans and results for a person to look at."""
