"""The package version (one place; ``lyapverify.__version__`` and every report read it)."""

__version__ = "0.1.0"
