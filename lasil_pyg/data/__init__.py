"""Data layer: raw pNEUMA files, the prepared per-period cache, preparation."""
