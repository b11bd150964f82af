"""mmstn_assets: offline pipeline from a linear face model to a geometry-image model file (no torch)."""

__version__ = "0.1.0"
