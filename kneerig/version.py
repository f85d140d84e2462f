"""The kneerig version, for provenance: the one definition (``pyproject.toml`` reads it from here,
so the package metadata says the same without being read at every start)."""

__version__ = "0.1.0"

__all__ = ["__version__"]
