"""Studies: sweeps of a manifest over parameters and seeds (``sweep``), and their figures (``plots``)."""
