"""Intel Open Image Denoise baseline on a tiny synthetic frame."""

import pytest
import torch

from fovden.baselines import OIDNDenoiser
from fovden.errors import FovdenError
from fovden.metrics import relmse


def _scene(h: int = 32, w: int = 32):
    """A smooth clean image, its noisy 1-spp-like version (exponential noise, mean 1), and aux."""
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    clean = torch.stack([0.2 + 0.6 * xx, 0.3 + 0.4 * yy, 0.5 + 0.0 * xx]).unsqueeze(0)
    g = torch.Generator().manual_seed(0)
    noisy = clean * -torch.rand(1, 1, h, w, generator=g).log()
    albedo = torch.full_like(clean, 0.7)
    normal = torch.zeros_like(clean)
    normal[:, 2] = 1.0  # camera-space +Z, facing the viewer
    return clean, noisy, albedo, normal


@pytest.mark.parametrize("quality", ["fast", "high"])
def test_oidn_lowers_error_and_keeps_shape(quality):
    clean, noisy, albedo, normal = _scene()
    with OIDNDenoiser(quality) as den:
        out = den(noisy, albedo, normal)
        again = den(noisy, albedo, normal)  # buffers reused: same answer
    assert out.shape == noisy.shape and out.dtype == torch.float32
    assert torch.isfinite(out).all()
    assert relmse(out, clean) < 0.1 * relmse(noisy, clean)
    assert torch.equal(out, again)


def test_oidn_rebinds_on_new_size_and_validates():
    clean, noisy, albedo, normal = _scene()
    den = OIDNDenoiser("fast", num_threads=1)
    try:
        small = den(noisy[..., :16, :24], albedo[..., :16, :24], normal[..., :16, :24])
        assert small.shape == (1, 3, 16, 24)
        assert den(noisy, albedo, normal).shape == (1, 3, 32, 32)
        with pytest.raises(ValueError):
            den(noisy, albedo[..., :16, :], normal)
    finally:
        den.close()
    with pytest.raises(RuntimeError):
        den(noisy, albedo, normal)
    with pytest.raises(FovdenError):
        OIDNDenoiser("ultra")
