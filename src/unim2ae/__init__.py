"""UniM2AE: multi-modal masked autoencoders with a unified 3D volume, in plain PyTorch."""

__version__ = "0.1.0"
