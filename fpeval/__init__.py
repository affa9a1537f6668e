"""fpeval: FastPillars evaluation and dataset conversion."""

__version__ = "0.1.0"
