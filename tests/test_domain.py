"""The surface-domain mask (NetworkConfig.domain_mask): kernels never mix sky, blank albedo and surfaces."""

import pytest
import torch

from fovden.infer import FoveatedDenoiser
from fovden.model import MultiScaleDenoiser, NetworkConfig
from fovden.model.features import domain_pyramid, surface_domain
from fovden.model.filtering import apply_domain_kernel, apply_kernel, apply_masked_kernel, domain_similarity
from fovden.model.network import load_checkpoint
from fovden.pyramid import upsample2x


def _domain(classes: torch.Tensor) -> torch.Tensor:
    """(1, 2, h, w) one-hot domain from an (h, w) class map: 0 surface, 1 escaped, 2 blank."""
    return torch.stack(((classes == 1).float(), (classes == 2).float()))[None]


def test_similarity_is_one_within_a_class_zero_across_and_the_shared_mass_of_mixes():
    surface, sky, blank = (_domain(torch.tensor([[c]])) for c in (0, 1, 2))
    for a in (surface, sky, blank):
        assert float(domain_similarity(a, a)) == 1.0
    for a, b in ((surface, sky), (surface, blank), (sky, blank)):
        assert float(domain_similarity(a, b)) == 0.0 == float(domain_similarity(b, a))
    half_sky = torch.tensor([0.5, 0.0]).view(1, 2, 1, 1)            # half sky, half surface
    quarter_blank = torch.tensor([0.0, 0.25]).view(1, 2, 1, 1)      # a quarter blank, the rest surface
    assert float(domain_similarity(half_sky, surface)) == 0.5
    assert float(domain_similarity(half_sky, sky)) == 0.5
    assert float(domain_similarity(half_sky, quarter_blank)) == 0.5   # min(.5,.75) + min(.5,0) + min(0,.25)


def test_surface_domain_reads_escaped_rays_and_blank_albedo_before_the_blank_rule():
    albedo = torch.full((1, 3, 2, 3), 0.5)
    depth = torch.ones(1, 1, 2, 3)
    depth[..., 0, 0] = 0.0                     # sky (its albedo is 0 in the format)
    albedo[..., 0, 0] = 0.0
    albedo[..., 1, 2] = 0.0                    # a black BSDF
    albedo[..., 1, 1] = torch.tensor([0.0, 0.0, 0.002])   # dark but not blank (one channel above 1e-3)
    d = surface_domain(albedo, depth)
    assert d.shape == (1, 2, 2, 3)
    assert d[0, 0].tolist() == [[1, 0, 0], [0, 0, 0]]
    assert d[0, 1].tolist() == [[0, 0, 0], [0, 0, 1]]
    pyr = domain_pyramid(d, 2)
    assert pyr[1].shape == (1, 2, 1, 2)
    assert float(pyr[1][0, 0, 0, 0]) == 0.25 and float(pyr[1][0, 1, 0, 1]) == 0.5   # class fractions


def test_one_domain_gives_the_plain_kernels():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 3, 9, 11, generator=g)
    logits = torch.randn(1, 25, 9, 11, generator=g) * 3
    same = torch.zeros(1, 2, 9, 11)
    assert torch.allclose(apply_domain_kernel(x, logits, same, 5), apply_kernel(x, logits, 5), atol=1e-6)
    mask = (torch.rand(1, 1, 9, 11, generator=g) > 0.4).float() * torch.rand(1, 1, 9, 11, generator=g)
    want, _ = apply_masked_kernel(x, logits[:, :9], mask, 3)
    assert torch.allclose(apply_domain_kernel(x, logits[:, :9], torch.ones(1, 2, 9, 11) * 0.3, 3, mask=mask),
                          want, atol=1e-6)


def test_a_thin_black_slat_against_the_sky_stays_black():
    """The selection set's dining room: blind slats (blank albedo, radiance ~0) one pixel high in
    front of a bright sky. A plain kernel spreads the sky over them, the masked one cannot."""
    h, w = 9, 12
    classes = torch.ones(h, w, dtype=torch.long)        # sky
    classes[4] = 2                                      # a slat
    classes[:, :3] = 0                                  # a wall on the left
    x = torch.full((1, 3, h, w), 5.0)                   # sky radiance
    x[..., 4, :] = 0.01                                 # the slat's
    x[..., :, :3] = 0.8                                 # the wall's illumination
    logits = torch.zeros(1, 25, h, w)                   # a box filter
    dom = _domain(classes)
    out = apply_domain_kernel(x, logits, dom, 5)
    assert torch.allclose(out[..., 4, 3:], torch.full_like(out[..., 4, 3:], 0.01))
    assert torch.allclose(out[..., :, :3], torch.full_like(out[..., :, :3], 0.8))
    sky = classes == 1
    assert torch.allclose(out[0, 0][sky], torch.full_like(out[0, 0][sky], 5.0))
    assert float(apply_kernel(x, logits, 5)[0, 0, 4, 6]) > 1.0            # what the plain kernel does


def _combine_inputs(h, w, seed=0, extreme=False):
    g = torch.Generator().manual_seed(seed)
    raw = torch.randn(1, 25 + 9 + 2, h, w, generator=g) * 3
    if extreme:
        raw = raw * 40
        raw[:, :, ::3] = raw[:, :, ::3].sign() * 1e4
    feats = torch.randn(1, 10, h, w, generator=g)
    feats[:, 0:3] = torch.rand(1, 3, h, w, generator=g) * 4
    feats[:, 6:9] = torch.rand(1, 3, h, w, generator=g) * 4
    valid = (torch.rand(1, h, w, generator=g) > 0.35).float()
    valid[:, : h // 3, : w // 3] = 0.0
    feats[:, 9] = valid
    coarse_up = upsample2x(torch.rand(1, 3, (h + 1) // 2, (w + 1) // 2, generator=g) * 4, size=(h, w))
    classes = torch.randint(0, 3, (h, w), generator=g)
    classes[h // 2:, w // 2:] = 0
    dom = _domain(classes)
    dom[..., : h // 4, :] = torch.rand(1, 2, h // 4, w, generator=g) * 0.5   # coarse-scale mixes
    return raw, feats, coarse_up, dom


def test_combine_with_the_domain_masks_the_kernels_and_the_compositor():
    model = MultiScaleDenoiser(NetworkConfig(widths=(4, 4)))
    raw, feats, coarse_up, dom = _combine_inputs(20, 30)
    plain = model._combine_kernel(raw, feats, coarse_up).result
    one = model._domain_terms(torch.zeros_like(dom), None, True, (20, 30))
    assert torch.allclose(model._combine_kernel(raw, feats, coarse_up, *one).result, plain, atol=1e-5)
    masked = model._combine_kernel(raw, feats, coarse_up, *model._domain_terms(dom, None, True, (20, 30)))
    assert not torch.allclose(masked.result, plain, atol=1e-3)
    d, gain = model._domain_terms(dom, None, True, (20, 30))
    assert gain.shape == (1, 1, 20, 30) and float(gain.min()) >= 0.0 and float(gain.max()) <= 1.0
    assert torch.allclose(masked.a, torch.sigmoid(raw[:, 34:35]) * gain)
    # without domain_mask (older weights) the domain is not read
    old = MultiScaleDenoiser(NetworkConfig(widths=(4, 4), domain_mask=False))
    assert old._domain_terms(dom, None, True, (20, 30)) == (None, None)


def test_checkpoints_without_the_field_load_without_the_mask(checkpoint_without):
    model = MultiScaleDenoiser(NetworkConfig(widths=(4, 4)))
    assert model.config.domain_mask                  # new networks have it
    old, _ = load_checkpoint(checkpoint_without(model, "domain_mask"))
    assert old.config.domain_mask is False


@pytest.mark.parametrize("size", [(37, 53), (2, 3), (9, 150)])
@pytest.mark.parametrize("coarse", [True, False], ids=["compositor", "coarsest"])
@pytest.mark.parametrize("extreme", [False, True], ids=["logits", "extreme-logits"])
def test_fused_combine_with_the_domain_equals_the_reference(fused, size, coarse, extreme):
    h, w = size
    model = MultiScaleDenoiser(NetworkConfig(widths=(4, 4)))
    raw, feats, coarse_up, dom = _combine_inputs(h, w, seed=h, extreme=extreme)
    if not coarse:
        coarse_up = None
    d, gain = model._domain_terms(dom, None, coarse, (h, w))
    ref = model._combine_kernel(raw, feats, coarse_up, d, gain).result
    got = fused.kernel_combine(raw.contiguous(memory_format=torch.channels_last), feats, coarse_up, 5, 3, False,
                               d, gain)
    assert torch.isfinite(got).all()
    diff = (got - ref).abs()
    assert torch.allclose(got, ref, rtol=1e-5, atol=3e-5), f"max diff {diff.max()}"
    assert float(diff.mean()) < 1e-6
    if h * w > 6:   # the domain is read
        plain = fused.kernel_combine(raw, feats, coarse_up, 5, 3, False)
        assert not torch.allclose(plain, got, atol=1e-3)


def _frame(h, w, seed=0, shift=0.0):
    """A frame with sky (top left), a blank-albedo emitter and one-pixel blank slats across the sky."""
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(1, 3, h, w, generator=g)
    n[:, 2] = n[:, 2].abs() + 0.5
    depth = torch.rand(1, 1, h, w, generator=g) + 1.0
    depth[..., : h // 3, : w // 2] = 0.0
    albedo = torch.rand(1, 3, h, w, generator=g) * 0.9 + 0.05
    albedo[..., : h // 3, : w // 2] = 0.0
    color = torch.rand(1, 3, h, w, generator=g) * 3
    color[..., : h // 3, : w // 2] = 6.0
    for y in range(2, h // 3, 4):                       # slats: hit, black, dark
        depth[..., y, 4: w // 2 - 4] = 1.5
        color[..., y, 4: w // 2 - 4] = 0.02
    albedo[..., h // 2: h // 2 + 6, w - 20: w - 8] = 0.0   # an emitter
    color[..., h // 2: h // 2 + 6, w - 20: w - 8] = 40.0
    motion = torch.zeros(1, 2, h, w)
    motion[:, 0] = shift
    return {"color": color, "albedo": albedo, "normal": torch.nn.functional.normalize(n, dim=1),
            "depth": depth, "motion": motion}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return MultiScaleDenoiser().eval()


def test_inference_reads_the_domain_and_matches_training(model):
    """Full inference (both paths) and training's unroll agree with the mask, and the mask is used."""
    from fovden.train.unroll import FrameInputs, unroll

    frames = [_frame(64, 96, seed=t, shift=1.0 if t else 0.0) for t in range(3)]
    ref = FoveatedDenoiser(model=model, full=True, channels_last=False, half_history=False, fused=False)
    fast = FoveatedDenoiser(model=model, full=True, half_history=False)
    with torch.no_grad():
        records = unroll(model, [FrameInputs.from_full_frame(**f) for f in frames])
    albedo_before = [f["albedo"].clone() for f in frames]
    for t, (f, rec) in enumerate(zip(frames, records)):
        a, b = ref(f).radiance, fast(f).radiance
        assert torch.equal(f["albedo"], albedo_before[t]), "the blank-albedo rule wrote into the caller's albedo"
        assert torch.allclose(a, rec.radiance, rtol=1e-4, atol=1e-5), f"frame {t}: inference differs from training"
        assert torch.allclose(b, a, rtol=1e-4, atol=1e-4), f"frame {t}: the fused path differs"
    plain = MultiScaleDenoiser(model.config.__class__(**{**model.config.to_dict(), "domain_mask": False,
                                                          "widths": tuple(model.config.widths)}))
    plain.load_state_dict(model.state_dict())
    other = FoveatedDenoiser(model=plain.eval(), full=True, half_history=False)(frames[0]).radiance
    assert not torch.allclose(other, FoveatedDenoiser(model=model, full=True, half_history=False)(frames[0]).radiance,
                              atol=1e-3)


@pytest.mark.parametrize("gaze", [(150.3, 100.7), (40.0, 20.0)])
def test_foveated_crops_read_the_domain_like_the_full_run(model, gaze):
    frame = _frame(216, 384)
    for use_fused in (False, True):
        fov = FoveatedDenoiser(model=model, halo=model.halo, fused=use_fused)(frame, gaze=gaze)
        full = FoveatedDenoiser(model=model, full=True, fused=use_fused)(frame)
        for i in (1, 2, 3):
            layer = fov.layers.get(i)
            if layer is None:
                continue
            x0, y0, x1, y1 = layer.box
            assert torch.allclose(layer.log_illum, full.layers[i].log_illum[..., y0:y1, x0:x1], atol=1e-4), \
                f"layer {i} (fused {use_fused}) differs from the full run"
