"""symnet: symmetry-aware 6D object pose estimation (SymCode + SymNet)."""

__version__ = "0.1.0"
