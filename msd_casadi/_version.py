"""The package version (one place: the generated C and the JSON records carry it)."""

__version__ = "0.1.0"
