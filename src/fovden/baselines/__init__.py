"""Denoisers that fovden is compared against (``fovden eval`` / ``fovden bench``)."""

from .oidn import OIDNDenoiser

__all__ = ["OIDNDenoiser"]
