"""mmstn_runtime: the differentiable 3DMM-STN (torch + h5py + numpy)."""

__version__ = "0.1.0"
