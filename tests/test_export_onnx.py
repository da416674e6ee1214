"""``fovden export onnx`` (issue 15): the ONNX UNets round-trip through ONNX Runtime, and the
manifest's formulas, written out here in numpy, rebuild a scale step and a whole frame.

Two exports: a small randomly initialised kernel-predicting network (per-scale widths with
alignments 4, 2, 2, 1, the history length, blank-albedo rule, surface-domain mask) and the shipped
weights (whatever they are: the formulas follow the manifest). The numpy code below reads only the manifest, the ONNX files and the
test vectors, as an engine would; docs/onnx.md is its prose.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

ort = pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (pip install 'fovden[export]')")
pytest.importorskip("onnxscript", reason="onnxscript, torch.onnx's exporter, is not installed "
                    "(pip install 'fovden[export]')")

from fovden.cli import main  # noqa: E402
from fovden.export_onnx import read_vector  # noqa: E402
from fovden.model import MultiScaleDenoiser, NetworkConfig, load_checkpoint, save_checkpoint  # noqa: E402
from fovden.model.network import default_weights_path  # noqa: E402

#: |ONNX Runtime - PyTorch| allowed, relative to the largest magnitude of the compared output.
REL_TOL = 1e-4


class Export:
    """One export folder with its manifest, ONNX Runtime sessions and the PyTorch network."""

    def __init__(self, out, weights):
        self.out = out
        self.manifest = json.loads((out / "manifest.json").read_text())
        self.model, _ = load_checkpoint(weights)
        self.sessions = {s["scale"]: ort.InferenceSession(str(out / s["file"]), providers=["CPUExecutionProvider"])
                         for s in self.manifest["scales"]}

    def vector(self, group, name):
        return read_vector(self.out, self.manifest["test_vectors"][group][name])

    def unet(self, scale, x):
        """Run scale's ONNX UNet on an aligned (N, C, H, W) float32 array."""
        s = self.manifest["scales"][scale - 1]
        return self.sessions[scale].run([s["output"]], {s["input"]: x.astype(np.float32)})[0]


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    root = tmp_path_factory.mktemp("onnx")
    torch.manual_seed(0)
    config = NetworkConfig(scale_widths=((8, 12, 16), (8, 12), (8, 12), (8,)), accumulate_input=True, energy_window=5,
                           energy_window_coarsest=7, band_gain=True, input_std=True, shrink_detail=2.0,
                           shrink_coarse=4.0, shrink_box=32.0, coarse_geometry=True, coarse_support=0.25)
    small = root / "small.pt"
    model = MultiScaleDenoiser(config)
    with torch.no_grad():                 # b = sigmoid(4 logit + 3) about 0.05: the detail band gain matters
        for unet in model.unets:
            unet.head.bias[-1] = -1.5
    save_checkpoint(small, model, meta={"note": "random init for tests"})
    assert main(["export", "onnx", "--weights", str(small), "--out", str(root / "small")]) == 0
    assert main(["export", "onnx", "--out", str(root / "shipped")]) == 0   # default: the shipped weights
    return {"small": Export(root / "small", small), "shipped": Export(root / "shipped", default_weights_path())}


@pytest.fixture(params=["small", "shipped"])
def export(request, exports):
    return exports[request.param]


def _close(got, want, rel=REL_TOL):
    err = float(np.abs(np.asarray(got, np.float64) - np.asarray(want, np.float64)).max())
    scale = max(float(np.abs(want).max()), 1e-6)
    assert err <= rel * scale, f"max |diff| {err:.3e} > {rel:g} * {scale:.3e}"
    return err


# ----------------------------------------------------------------------------- the manifest

def test_manifest_describes_the_checkpoint(export):
    import onnx

    m, model = export.manifest, export.model
    c = model.config
    assert m["format"] == "fovden-onnx" and m["network_config"] == c.to_dict() and m["prediction"] == c.prediction
    assert [f["name"] for f in m["feature_channels"]] == list(c.feature_channels)
    assert [o["name"] for o in m["output_channels"]] == list(c.output_channels)
    for s, unet in zip(m["scales"], model.unets):
        has_coarse = s["scale"] < c.n_scales
        assert s["input_channels"] == list(c.feature_channels) + (list(c.coarse_channels) if has_coarse else [])
        assert s["alignment"] == unet.alignment
        graph = onnx.load(str(export.out / s["file"]))
        assert graph.opset_import[0].version == m["opset"]
        dims = graph.graph.input[0].type.tensor_type.shape.dim
        assert dims[1].dim_value == len(s["input_channels"]) and all(d.dim_param for d in (dims[0], dims[2], dims[3]))
        meta = {p.key: p.value for p in graph.metadata_props}
        assert meta["fovden.inputs"].split(",") == s["input_channels"]
    if c.prediction == "kernel":
        assert m["constants"]["kernel_size"] == c.kernel_size and "blank_albedo" in m["constants"]
        assert "n" in m["definitions"]
    else:
        assert "kernel_size" not in m["constants"] and "n" not in m["definitions"]


def test_small_export_has_per_scale_alignments(exports):
    assert [s["alignment"] for s in exports["small"].manifest["scales"]] == [4, 2, 2, 1]


# ----------------------------------------------------------------------------- UNets: ORT == PyTorch

def test_onnx_unets_match_pytorch_on_test_vectors_and_another_size(export):
    rng = np.random.default_rng(1)
    for s in export.manifest["scales"]:
        i, a = s["scale"], s["alignment"]
        x = export.vector(f"scale{i}", "unet_input")
        assert x.shape[-2] % a == 0 and x.shape[-1] % a == 0
        _close(export.unet(i, x), export.vector(f"scale{i}", "unet_output"))
        # dynamic batch, height and width: another size than the export's example and the vectors'
        y = rng.standard_normal((2, x.shape[1], 5 * a, 9 * a)).astype(np.float32)
        with torch.no_grad():
            want = export.model.unets[i - 1](torch.from_numpy(y)).numpy()
        _close(export.unet(i, y), want)


# ----------------------------------------------------------------------------- the manifest's formulas

def down(x):
    """2x2 box average; odd sizes replicate the last row / column first (manifest operators.down)."""
    if x.shape[-2] % 2:
        x = np.concatenate((x, x[..., -1:, :]), axis=-2)
    if x.shape[-1] % 2:
        x = np.concatenate((x, x[..., -1:]), axis=-1)
    return 0.25 * (x[..., 0::2, 0::2] + x[..., 1::2, 0::2] + x[..., 0::2, 1::2] + x[..., 1::2, 1::2])


def _up_axis(x, axis):
    n = x.shape[axis]
    k = np.arange(n)
    prev, nxt = np.take(x, np.maximum(k - 1, 0), axis), np.take(x, np.minimum(k + 1, n - 1), axis)
    even, odd = 0.25 * prev + 0.75 * x, 0.75 * x + 0.25 * nxt       # rows 2k, 2k + 1
    out = np.stack((even, odd), axis=axis + 1)
    return out.reshape(x.shape[:axis] + (2 * n,) + x.shape[axis + 1:])


def up(x, size):
    """Bilinear 2x, align_corners=False, cropped to ``size`` (manifest operators.up)."""
    return _up_axis(_up_axis(x, 2), 3)[..., :size[0], :size[1]]


def low_pass(x):
    return up(down(x), x.shape[-2:])


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def softmax(logits):
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def taps(x, k):
    """The k*k shifted copies of x, row-major (dy, then dx), replicate borders."""
    r = k // 2
    h, w = x.shape[-2:]
    xp = np.pad(x, ((0, 0), (0, 0), (r, r), (r, r)), mode="edge")
    return [xp[..., dy:dy + h, dx:dx + w] for dy in range(k) for dx in range(k)]


def channel(names, name):
    return names.index(name)


def similarity(p, q):
    """The manifest's s(p, q) of two (1, 2, h, w) surface domains."""
    de, db = p[:, 0:1] - q[:, 0:1], p[:, 1:2] - q[:, 1:2]
    return 1.0 - 0.5 * (np.abs(de) + np.abs(db) + np.abs(de + db))


def masked_kernel(x, wts, k, dom, mask, eps, energy=False):
    """sum_j w_j s(p_j, p) mask(p_j) x(p_j) / max(sum_j w_j s(p_j, p) mask(p_j), eps) (the manifest's F and H);
    with ``energy`` also sum_j w'_j^2 of the normalised weights w'."""
    num, den, sq = 0.0, 0.0, 0.0
    for j, (tx, td, tm) in enumerate(zip(taps(x, k), taps(dom, k), taps(mask, k))):
        wj = wts[:, j:j + 1] * similarity(td, dom) * tm
        num, den, sq = num + wj * tx, den + wj, sq + wj * wj
    den = np.maximum(den, eps)
    return (num / den, sq / den ** 2) if energy else num / den


def luma(m):
    """x -> lum(x), the manifest's constants.luminance per pixel."""
    lum_w = np.asarray(m["constants"]["luminance"], np.float64).reshape(1, 3, 1, 1)
    return lambda x: (x * lum_w).sum(axis=1, keepdims=True)


def noise_var(m, scale, f64, feats, F, w_sq, l2_mean):
    """The manifest's var_F of a scale's filtered result F. ``l2_mean``: sum_j w'_j lum(L_in)(p_j)^2
    under F's normalised weights."""
    cst = m["constants"]
    lum = luma(m)
    l = lum(np.maximum(np.expm1(f64[:, [channel(feats, f"illum.{c}") for c in "RGB"]]), 0.0))
    inv_n = f64[:, [channel(feats, "history.length")]]
    rs = f64[:, [channel(feats, "accum.relstd")]]
    temporal = (rs * l) ** 2 * np.clip(inv_n, 1.0 / cst["shrink_n_max"], 1.0) * 4.0 ** -(scale - 1)
    spatial = np.maximum(l2_mean - (lum(F) - l) ** 2, 0.0)            # l2_mean: sum_j w'_j (l_j - l)^2
    return np.where(inv_n < cst["one_sample_inv_n"], temporal, spatial) * w_sq


def shrink_box(m, f64, feats, F, var, l_in, domain, coarse_up):
    """The manifest's shrinkage towards the box mean (network_config.shrink_box): F = T + g_t (F - T),
    T the input's edge-stopped box mean capped at max(F, U), var the var_F of F before it."""
    cst = m["constants"]
    assert any("g_t" in step for step in m["combine"]["steps"])
    assert any("min(T, max(F, U))" in step for step in m["combine"]["steps"])
    k = cst["kernel_size"]
    nx, ny = f64[:, [channel(feats, "normal.X")]], f64[:, [channel(feats, "normal.Y")]]
    nz = np.sqrt(np.maximum(1.0 - nx ** 2 - ny ** 2, 0.0))
    z = f64[:, [channel(feats, "depth.Z")]]
    r = k // 2
    dtaps = taps(domain, k) if domain is not None else None
    num, den = 0.0, 0.0
    for j, (tx, ty, tz, tzz, tl) in enumerate(zip(taps(nx, k), taps(ny, k), taps(nz, k), taps(z, k), taps(l_in, k))):
        dist = max(abs(j // k - r), abs(j % k - r), 1)
        e = np.clip(tx * nx + ty * ny + tz * nz, 0.0, 1.0) ** cst["box_normal_power"]
        e = e * np.exp(-np.abs(tzz - z) / (cst["box_depth_sigma"] * np.maximum(np.abs(z), 1e-4) * dist))
        if domain is not None:
            e = e * similarity(dtaps[j], domain)
        num, den = num + e * tl, den + e
    T = num / np.maximum(den, 1e-12)
    U = cst["box_cap"] * (l_in if coarse_up is None else np.maximum(np.expm1(coarse_up), 0.0))
    T = np.minimum(T, np.maximum(F, U))
    tl = luma(m)(F - T)
    return T + tl ** 2 / (tl ** 2 + cst["shrink_box"] * var + cst["shrink_eps"]) * (F - T)


def shrink_gains(m, F, lp, coarse_up, var):
    """The manifest's band shrinkage (network_config.shrink_detail / shrink_coarse): (g_b, g_a); var:
    var_F of the kernel's own F."""
    cst = m["constants"]
    lum = luma(m)
    def gain(band, lam):
        return band ** 2 / (band ** 2 + lam * var + cst["shrink_eps"]) if lam > 0 else np.ones_like(var)
    return (gain(lum(F - lp), cst["shrink_detail"]),
            gain(lum(lp - np.maximum(np.expm1(coarse_up), 0.0)), cst["shrink_coarse"]))


def scale_step(export, scale, features, coarse, domain=None, coarse_domain=None):
    """One scale from the manifest: UNet input, padding, ONNX UNet, combine (numpy, float64).
    ``domain`` / ``coarse_domain``: the scale's and the coarser scale's surface domains (a network
    with ``domain_mask``)."""
    m = export.manifest
    s = m["scales"][scale - 1]
    feats = [f["name"] for f in m["feature_channels"]]
    outs = [o["name"] for o in m["output_channels"]]
    h, w = features.shape[-2:]
    x = features
    coarse_up = None
    if coarse is not None:
        coarse_up = up(coarse.astype(np.float64), (h, w))
        x = np.concatenate((features, coarse_up), axis=1)
    a_ = s["alignment"]
    x = np.pad(x, ((0, 0), (0, 0), (0, (-h) % a_), (0, (-w) % a_)), mode="edge")
    raw = export.unet(scale, x)[..., :h, :w].astype(np.float64)
    f64 = features.astype(np.float64)
    illum = f64[:, [channel(feats, f"illum.{c}") for c in "RGB"]]
    hist = f64[:, [channel(feats, f"history.{c}") for c in "RGB"]]
    v = f64[:, [channel(feats, "history.valid")]]
    alpha = sigmoid(raw[:, [channel(outs, "temporal.alpha")]]) * v
    a = sigmoid(raw[:, [channel(outs, "compositor.a")]])
    if m["prediction"] == "direct":
        f = raw[:, [channel(outs, f"out.{c}") for c in "RGB"]]
        if m["network_config"]["residual_input"]:
            f = f + illum
        c = f if coarse_up is None else f - a * low_pass(f) + a * coarse_up
        return renormalised(m, c + alpha * (hist - c), illum, coarse, (h, w))
    k, kh = m["constants"]["kernel_size"], m["constants"]["history_kernel_size"]
    kern = softmax(raw[:, [i for i, n in enumerate(outs) if n.startswith("kernel.")]])
    hkern = softmax(raw[:, [i for i, n in enumerate(outs) if n.startswith("hkernel.")]])
    l_in = np.maximum(np.expm1(illum), 0.0)
    masked = m["constants"].get("domain_mask", False)
    assert masked == (domain is not None)
    a_gain = 1.0
    lum_w = np.asarray(m["constants"].get("luminance", [0.0, 0.0, 0.0]), np.float64).reshape(1, 3, 1, 1)
    lc = (l_in * lum_w).sum(axis=1, keepdims=True)                   # lum(L_in) at the centre
    dl2 = [(t - lc) ** 2 for t in taps(lc, k)]                        # (l_j - l)^2, the shrinkage's spread
    if masked:
        F, w_sq = masked_kernel(l_in, kern, k, domain, np.ones_like(v), m["constants"]["domain_kernel_eps"], energy=True)
        wsum = sum(kern[:, j:j + 1] * similarity(td, domain) for j, td in enumerate(taps(domain, k)))
        l2_mean = sum(kern[:, j:j + 1] * similarity(td, domain) * d for j, (td, d) in enumerate(zip(taps(domain, k), dl2)))
        l2_mean = l2_mean / np.maximum(wsum, m["constants"]["domain_kernel_eps"])
        if coarse_up is not None:
            a_gain = similarity(up(coarse_domain, (h, w)), domain)
    else:
        F = sum(kern[:, j:j + 1] * t for j, t in enumerate(taps(l_in, k)))
        w_sq = (kern ** 2).sum(axis=1, keepdims=True)
        l2_mean = sum(kern[:, j:j + 1] * d for j, d in enumerate(dl2))
    var = noise_var(m, scale, f64, feats, F, w_sq, l2_mean) if "shrink_detail" in m["constants"] else None
    geo = coarse_up is not None and m["constants"].get("coarse_geometry", False)   # network_config.coarse_geometry
    if geo:
        assert any(step.startswith("G = min(J,") for step in m["combine"]["steps"])
        J, S = joint_bilateral(m, f64, feats, coarse.astype(np.float64), domain, coarse_domain)
        F_kernel = F
        if "coarse_support" in m["constants"]:              # network_config.coarse_support
            assert any(step.startswith("g_s = ") for step in m["combine"]["steps"])
            surf = 1.0 if domain is None else np.clip(1.0 - domain[:, 0:1] - domain[:, 1:2], 0.0, 1.0)
            a_gain = a_gain * (1.0 - surf * (1.0 - np.clip(S, 0.0, 1.0) ** m["constants"]["coarse_support"]))
    if m["constants"].get("shrink_box", 0.0) > 0:           # network_config.shrink_box, every scale
        F = shrink_box(m, f64, feats, F, var, l_in, domain, coarse_up)
    if geo:   # the compositor and the band shrinkage read G (the box's cap read the plain coarse_up)
        G = np.minimum(J, np.maximum(np.maximum(np.expm1(coarse_up), 0.0), m["constants"]["box_cap"] * F_kernel))
        coarse_up = np.log1p(G)
    C = F
    if coarse_up is not None:
        b = 1.0
        if "compositor.b" in outs:                           # network_config.band_gain
            assert any("(1 - b)" in step for step in m["combine"]["steps"])
            b = sigmoid(4.0 * raw[:, [channel(outs, "compositor.b")]] + 3.0)
        lp = low_pass(F)
        if "shrink_detail" in m["constants"]:                # network_config.shrink_detail / shrink_coarse
            assert any("g_b" in step for step in m["combine"]["steps"])
            g_b, g_a = shrink_gains(m, F, lp, coarse_up, var)
            a, b = 1.0 - (1.0 - a) * g_a, b * g_b
        a = a * a_gain
        C = np.maximum(F - a * lp + a * np.maximum(np.expm1(coarse_up), 0.0) - (1.0 - b) * (F - lp), 0.0)
    l_hist = np.maximum(np.expm1(hist), 0.0)
    if masked:
        H = masked_kernel(l_hist, hkern, kh, domain, v, m["constants"]["masked_kernel_eps"])
    else:
        num = sum(hkern[:, j:j + 1] * t for j, t in enumerate(taps(l_hist * v, kh)))
        den = sum(hkern[:, j:j + 1] * t for j, t in enumerate(taps(v, kh)))
        H = num / np.maximum(den, m["constants"]["masked_kernel_eps"])
    return renormalised(m, np.log1p(C + alpha * (H - C)), illum, coarse, (h, w))


def joint_bilateral(m, f64, feats, coarse, domain, coarse_domain):
    """The manifest's joint bilateral upsampling J of the coarser result (network_config.coarse_geometry):
    ``(J (N, 3, h, w) linear, S (N, 1, h, w) its support)``; ``domain`` / ``coarse_domain`` the surface domains
    (None without the mask)."""
    cst = m["constants"]
    nxy = f64[:, [channel(feats, "normal.X"), channel(feats, "normal.Y")]]
    z = f64[:, [channel(feats, "depth.Z")]]
    h, w = z.shape[-2:]
    geo = np.concatenate((nxy, z), axis=1)
    geo = np.pad(geo, ((0, 0), (0, 0), (0, h % 2), (0, w % 2)), mode="edge")
    geo = 0.25 * (geo[..., 0::2, 0::2] + geo[..., 1::2, 0::2] + geo[..., 0::2, 1::2] + geo[..., 1::2, 1::2])
    if domain is not None:
        geo = np.concatenate((geo, coarse_domain.astype(np.float64)), axis=1)
    c_lin = np.maximum(np.expm1(coarse), 0.0)

    def unit(n):
        return n[:, 0:1], n[:, 1:2], np.sqrt(np.maximum(1.0 - n[:, 0:1] ** 2 - n[:, 1:2] ** 2, 0.0))

    def minmod(a, b):
        return np.where(a * b > 0, np.where(np.abs(a) < np.abs(b), a, b), 0.0)

    zp = np.pad(z, ((0, 0), (0, 0), (1, 1), (1, 1)), mode="edge")
    gx = minmod(zp[..., 1:-1, 2:] - z, z - zp[..., 1:-1, :-2])
    gy = minmod(zp[..., 2:, 1:-1] - z, z - zp[..., :-2, 1:-1])

    def axis_taps(n, nc):
        src = np.maximum((np.arange(n) + 0.5) * 0.5 - 0.5, 0.0)
        i0 = np.floor(src)
        return [(i0.astype(int), 1.0 - (src - i0)), (np.minimum(i0 + 1, nc - 1).astype(int), src - i0)]

    nx, ny, nz = unit(nxy)
    num, den, sup = 0.0, 0.0, 0.0
    for iy, wy in axis_taps(h, geo.shape[-2]):
        for ix, wx in axis_taps(w, geo.shape[-1]):
            tg = geo[:, :, iy][:, :, :, ix]
            tc = c_lin[:, :, iy][:, :, :, ix]
            b = wy.reshape(1, 1, h, 1) * wx.reshape(1, 1, 1, w)
            oy = (2.0 * iy + 0.5 - np.arange(h)).reshape(1, 1, h, 1)
            ox = (2.0 * ix + 0.5 - np.arange(w)).reshape(1, 1, 1, w)
            tx, ty, tz = unit(tg[:, 0:2])
            e = np.clip(tx * nx + ty * ny + tz * nz, 0.0, 1.0) ** cst["box_normal_power"]
            e = e * np.exp(-np.abs(tg[:, 2:3] - (z + gx * ox + gy * oy))
                           / (cst["box_depth_sigma"] * np.maximum(np.abs(z), 1e-4)))
            if domain is not None:
                e = e * similarity(tg[:, 3:5], domain)
            wj = b * (e + cst["jbu_floor"])
            num, den, sup = num + wj * tc, den + wj, sup + b * e
    return num / den, sup


def box(x, k):
    """k x k box mean, replicate borders (manifest operators.box<k>)."""
    return sum(taps(x, k)) / (k * k)


def renormalised(m, result, illum, coarse, size):
    """The manifest's energy renormalisation step (network_config.energy_window > 0)."""
    cfg = m["network_config"]
    k = cfg.get("energy_window", 0)
    if not k:
        return result
    if coarse is None and cfg.get("energy_window_coarsest"):
        k = cfg["energy_window_coarsest"]
    assert any("energy renormalisation" in step for step in m["combine"]["steps"])
    x = np.maximum(np.expm1(result), 0.0)
    if coarse is None:                                   # the coarsest scale: its own input
        t = np.maximum(np.expm1(illum), 0.0)
    else:                                                # the coarser result, upsampled linearly
        t = up(np.maximum(np.expm1(coarse.astype(np.float64)), 0.0), size)
    r = cfg["energy_ratio_max"]
    u = x if coarse is None else low_pass(x)
    y = x * np.clip((box(t, k) + 1e-6) / (box(u, k) + 1e-6), 1.0 / r, r)
    return np.log1p(np.minimum(y, np.maximum(x, np.max(taps(t, k), axis=0))))


def test_one_scale_step_from_the_manifest_matches_run_scale(export):
    n = export.manifest["n_scales"]
    vec = export.manifest["test_vectors"]
    dom = {i: export.vector(f"scale{i}", "domain") if "domain" in vec[f"scale{i}"] else None for i in range(1, n + 1)}
    assert (dom[1] is not None) == export.manifest["constants"].get("domain_mask", False)
    if dom[1] is not None:                               # the vectors hold sky and blank albedo
        assert dom[1][:, 0].max() == 1.0 and dom[1][:, 1].max() == 1.0
    for scale in range(1, n + 1):
        feats = export.vector(f"scale{scale}", "features")
        coarse = export.vector(f"scale{scale}", "coarse") if scale < n else None
        cdom = dom.get(scale + 1)
        torch_dom = [None if d is None else torch.from_numpy(d) for d in (dom[scale], cdom)]
        with torch.no_grad():
            want = export.model.run_scale(scale, torch.from_numpy(feats),
                                          None if coarse is None else torch.from_numpy(coarse),
                                          domain=torch_dom[0], coarse_domain=torch_dom[1]).result.numpy()
        _close(want, export.vector(f"scale{scale}", "result"), rel=1e-6)   # the vectors are run_scale's
        _close(scale_step(export, scale, feats, coarse, dom[scale], cdom), want)


def warp(p, motion, mode="bilinear"):
    """Gather the previous frame's p at (x + motion.X, y + motion.Y), clamped (manifest operators.warp)."""
    _, _, h, w = p.shape
    ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    sx = np.clip(xs + motion[0, 0].astype(np.float64), 0, w - 1)
    sy = np.clip(ys + motion[0, 1].astype(np.float64), 0, h - 1)
    if mode == "nearest":
        return p[:, :, np.rint(sy).astype(int), np.rint(sx).astype(int)]
    x0, y0 = np.floor(sx).astype(int), np.floor(sy).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = sx - x0, sy - y0
    return ((1 - fy) * ((1 - fx) * p[:, :, y0, x0] + fx * p[:, :, y0, x1])
            + fy * ((1 - fx) * p[:, :, y1, x0] + fx * p[:, :, y1, x1]))


def test_whole_frame_step_from_the_manifest_matches_the_network(export):
    m = export.manifest
    cfg, k = m["network_config"], m["constants"]
    v = {name: export.vector("frame", name).astype(np.float64) for name in m["test_vectors"]["frame"]}
    color, albedo, normal, depth, motion = (v[n] for n in ("color", "albedo", "normal", "depth", "motion"))
    _, _, hh, ww = color.shape
    hit = depth > 0
    # the surface domain, from the frame's own albedo (manifest: combine steps, D_i)
    domains = None
    if k.get("domain_mask"):
        dom = np.concatenate((~hit, hit & (albedo.max(axis=1, keepdims=True) < k["blank_albedo"])), axis=1)
        domains = [dom.astype(np.float64)]
        for _ in range(cfg["n_scales"] - 1):
            domains.append(down(domains[-1]))
    # demodulation factor and depth scale (manifest definitions)
    if "blank_albedo" in k:
        albedo = np.where(hit & (albedo.max(axis=1, keepdims=True) < k["blank_albedo"]), 1.0, albedo)
    d = np.where(hit, albedo + k["demod_eps"], 1.0 + k["demod_eps"])
    _close(d, v["d"], rel=1e-6)
    depth_scale = depth[hit].mean() if hit.any() else 1.0
    _close(depth_scale, v["depth_scale"], rel=1e-6)
    # reprojection: history, validity, history length
    history = warp(v["prev_radiance"], motion)
    wd, wn = warp(v["prev_depth"], motion), warp(v["prev_normal"], motion)
    ys, xs = np.meshgrid(np.arange(hh) + 0.5, np.arange(ww) + 0.5, indexing="ij")
    px, py = xs + motion[0, 0], ys + motion[0, 1]
    in_bounds = (px >= 0) & (px <= ww) & (py >= 0) & (py <= hh)
    surface = hit & (wd > 0) & (np.abs(wd - depth) < k["depth_rel_tol"] * depth) \
        & ((wn * normal).sum(axis=1, keepdims=True) > k["normal_cos_tol"])
    valid = (in_bounds & (surface | (~hit & (wd <= 0)))).astype(np.float64)
    assert 0 < valid.mean() < 1                                   # part valid, part disoccluded
    assert (valid == v["valid"]).all()
    _close(history, v["history"], rel=1e-5)
    # the input exposure k (manifest definitions k, exposed): the network sees k * colour and history
    kx = float(v["exposure"].reshape(())) if "exposure_key" in k else 1.0
    if "exposure_key" in k:
        assert m["definitions"]["k"].startswith("the sequence's input exposure") and kx != 1.0
    color, history = kx * color, kx * history
    parts = [color, normal[:, :2], depth / depth_scale, history, valid]
    if cfg["history_length"]:
        n = np.where(valid > 0, np.minimum(warp(v["prev_length"], motion, "nearest") + 1,
                                           k["history_length_max"]), 1.0)
        assert (n == v["length"]).all()
        parts.append(1.0 / n)
        if cfg.get("accumulate_input"):                            # SVGF's accumulation of the input
            prev_acc = kx * warp(v["prev_acc"], motion)             # kept in the scene's units
            acc = prev_acc[:, 0:3] + np.maximum(cfg["accumulate_alpha_min"], 1.0 / n) * (color - prev_acc[:, 0:3])
            if cfg.get("input_std"):                               # its moments and accum.relstd
                lw = np.array(k["luminance"]).reshape(1, 3, 1, 1)
                alpha = np.maximum(cfg["accumulate_alpha_min"], 1.0 / n)
                l2 = ((color * lw).sum(axis=1, keepdims=True)) ** 2
                rms = np.sqrt(prev_acc[:, 3:4] ** 2 + alpha * (l2 - prev_acc[:, 3:4] ** 2))
                acc = np.concatenate((acc[:, 0:3], rms), axis=1)
                mean = (acc[:, 0:3] * lw).sum(axis=1, keepdims=True)
                relstd = np.minimum(np.sqrt(np.maximum(rms ** 2 - mean ** 2, 0)) / (np.maximum(mean, 0)
                                                                                      + k["relstd_eps"]), k["relstd_max"])
                assert relstd.max() > 0.05                            # the moments differ from the mean's square
            _close(acc / kx, v["acc"], rel=1e-5)
            parts[0] = acc[:, 0:3]
            if cfg.get("input_std"):
                parts.append(relstd)
    # feature pyramid: average the linear values, demodulate per scale, log1p
    lin, dd = np.concatenate(parts, axis=1), d                   # the manifest's feature order
    feats = [f["name"] for f in m["feature_channels"]]
    assert feats[:6] == ["illum.R", "illum.G", "illum.B", "normal.X", "normal.Y", "depth.Z"]
    illum, hist = [feats.index(f"illum.{c}") for c in "RGB"], [feats.index(f"history.{c}") for c in "RGB"]
    if not cfg["demodulate_per_scale"]:
        lin[:, illum] /= d
        lin[:, hist] /= d
    pyramid = []
    for i in range(1, cfg["n_scales"] + 1):
        f = lin.copy()
        if cfg["demodulate_per_scale"]:
            f[:, illum] /= dd
            f[:, hist] /= dd
        f[:, illum], f[:, hist] = np.log1p(np.maximum(f[:, illum], 0)), np.log1p(np.maximum(f[:, hist], 0))
        want = export.vector(f"scale{i}", "features")
        if cfg.get("input_std"):   # sqrt(rms^2 - L^2) of a low-variance pixel: float32 rounding of rms^2
            r = feats.index("accum.relstd")   # (~2.4e-7 rms^2) becomes up to ~5e-4 of relstd
            assert np.abs(f[:, r] - want[:, r]).max() < 2e-3
            _close(np.delete(f, r, axis=1), np.delete(want, r, axis=1), rel=1e-5)
        else:
            _close(f, want, rel=1e-5)
        pyramid.append(f.astype(np.float32))
        lin, dd = down(lin), down(dd)
    # scales coarse to fine, then re-modulation
    coarse = None
    for i in range(cfg["n_scales"], 0, -1):
        dom_i = None if domains is None else domains[i - 1]
        dom_c = None if domains is None or i == cfg["n_scales"] else domains[i]
        coarse = scale_step(export, i, pyramid[i - 1], coarse, dom_i, dom_c)
        _close(coarse, export.vector(f"scale{i}", "result"))
    radiance = np.maximum(np.expm1(coarse), 0.0) * d / kx
    _close(radiance, v["radiance"])


# ----------------------------------------------------------------------------- user errors

def test_missing_exporter_packages_and_bad_vector_size_are_one_line_errors(tmp_path, capsys, monkeypatch):
    from fovden import export_onnx

    assert main(["export", "onnx", "--out", str(tmp_path / "x"), "--vector-size", "4x4"]) == 2
    assert "at least 8x8" in capsys.readouterr().err
    monkeypatch.setattr(export_onnx, "_importable", lambda module: False)
    assert main(["export", "onnx", "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "pip install 'fovden[export]'" in err and "onnxscript" in err
    assert not (tmp_path / "y").exists()
