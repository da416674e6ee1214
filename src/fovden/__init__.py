"""fovden: foveated Monte-Carlo denoising."""
__version__ = "0.1.0"
