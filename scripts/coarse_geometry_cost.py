#!/usr/bin/env python
"""scripts/coarse_geometry_cost.py OUT.json: kernel-real-v14 against kernel-real-v15 (the same weights, coarse_geometry off / on)
on one synthetic 1920x1080 frame, interleaved frame by frame (8 rounds after 2 warm-up), foveated centre and
corner; and fused joint_bilateral_up alone at the scales' sizes."""
import json, sys, time, statistics, platform, torch
from fovden.infer import FoveatedDenoiser
from fovden import kernels
from fovden.model.filtering import BOX_DEPTH_SIGMA, JBU_FLOOR
torch.set_num_threads(2)
g = torch.Generator().manual_seed(0)
h, w = 1080, 1920
fr = {"color": torch.rand(1, 3, h, w, generator=g) ** 3 * 2, "albedo": torch.rand(1, 3, h, w, generator=g) * 0.8 + 0.1,
      "normal": torch.nn.functional.normalize(torch.randn(1, 3, h, w, generator=g) * 0.1 + torch.tensor([0, 0, 1.0]).view(1, 3, 1, 1), dim=1),
      "depth": torch.rand(1, 1, h, w, generator=g) * 0.1 + 3.0, "motion": torch.zeros(1, 2, h, w)}
dens = {n: FoveatedDenoiser(weights=f"weights-wip/kernel-real-{n}.pt", sanitize=False) for n in ("v14", "v15")}
times = {n: {"centre": [], "corner": []} for n in dens}
with torch.no_grad():
    for n, d in dens.items():
        for _ in range(2): d(fr, gaze=(960, 540)); d(fr, gaze=(0, 0))
    for r in range(8):
        for n, d in dens.items():
            for gname, gz in (("centre", (960.0, 540.0)), ("corner", (0.0, 0.0))):
                t = time.perf_counter(); d(fr, gaze=gz); times[n][gname].append((time.perf_counter() - t) * 1e3)
m = kernels.load(); alone = {}
for hh, ww in ((1080, 1920), (540, 960), (270, 480), (292, 292), (330, 330), (270, 360)):
    feats = torch.rand(1, 12, hh, ww, generator=g).contiguous(memory_format=torch.channels_last); feats[:, 3:5] *= 0.5
    coarse = torch.rand(1, 3, (hh + 1) // 2, (ww + 1) // 2, generator=g); dom = torch.zeros(1, 2, hh, ww)
    f = lambda: m.joint_bilateral_up(coarse, feats, dom, None, BOX_DEPTH_SIGMA, JBU_FLOOR)
    f(); reps = 5 if hh > 500 else 20; t = time.perf_counter()
    for _ in range(reps): f()
    alone[f"{ww}x{hh}"] = (time.perf_counter() - t) / reps * 1e3
out = {"machine": platform.processor() or "AMD EPYC", "threads": 2,
       "median_ms": {n: {k: statistics.median(v) for k, v in times[n].items()} for n in times},
       "frames_ms": times, "joint_bilateral_up_alone_ms": alone}
json.dump(out, open(sys.argv[1], "w"), indent=1)
print(json.dumps(out["median_ms"]), {k: round(v, 2) for k, v in alone.items()})
