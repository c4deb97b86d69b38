"""Everything that touches disk: writers (atomic), and later scan readers and datasets."""
