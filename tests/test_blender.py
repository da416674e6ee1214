"""Blender Cycles in: ``fovden render --blend`` and ``fovden import cycles`` on real Cycles renders.

A tiny scene is built through ``bpy`` in Blender's own interpreter (``$FOVDEN_BLENDER_PYTHON`` or
``.venv/blender``, see :func:`fovden.blender.render.blender_python`): a textured wall facing the
camera with sky on both sides, a sphere moving sideways and a cube; the camera trucks and pans
for two frames, then only pans. 64x36 px, CPU Cycles on one thread, a few samples.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import numpy as np
import pytest
import torch

from fovden.errors import RenderError

try:
    from fovden.blender.render import blender_python
    BLENDER_PYTHON = blender_python()
    SKIP = None
except RenderError as exc:
    BLENDER_PYTHON, SKIP = None, str(exc)

pytestmark = pytest.mark.skipif(SKIP is not None, reason=f"bpy not available: {SKIP}")

W, H = 64, 36
WALL_Y = 3.0        # the wall plane y = 3, facing -y; the camera starts at y = -6 looking along +y
CAM_Y = -6.0
FRAMES = (1, 4)

SCENE_SCRIPT = r'''
import bpy, math, sys
out_blend, mb_dir, small_dir = sys.argv[1:4]
bpy.ops.wm.read_factory_settings(use_empty=True)
s = bpy.context.scene
s.render.engine = "CYCLES"; s.cycles.device = "CPU"
s.render.threads_mode = "FIXED"; s.render.threads = 1
s.render.resolution_x, s.render.resolution_y, s.render.resolution_percentage = 64, 36, 100
s.frame_start, s.frame_end = 1, 4
s.render.fps = 24

def material(name, scale, c1, c2):
    m = bpy.data.materials.new(name)
    nt = m.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    tex = nt.nodes.new("ShaderNodeTexNoise"); tex.inputs["Scale"].default_value = scale
    tex.inputs["Detail"].default_value = 0.0
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.elements[0].color = (*c1, 1); ramp.color_ramp.elements[1].color = (*c2, 1)
    coord = nt.nodes.new("ShaderNodeTexCoord")
    nt.links.new(coord.outputs["Object"], tex.inputs["Vector"])
    nt.links.new(tex.outputs["Fac"], ramp.inputs["Fac"])
    nt.links.new(ramp.outputs["Color"], bsdf.inputs["Color"])
    nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return m

bpy.ops.mesh.primitive_plane_add(size=4, location=(0, 3.0, 1.0), rotation=(math.pi / 2, 0, 0))
wall = bpy.context.object; wall.name = "Wall"; wall.data.materials.append(material("wall", 1.5, (0.1, 0.2, 0.3), (0.9, 0.8, 0.6)))
bpy.ops.mesh.primitive_uv_sphere_add(radius=0.6, location=(-0.8, 0, 1.0), segments=32, ring_count=16)
ball = bpy.context.object; ball.name = "Ball"; bpy.ops.object.shade_smooth()
ball.data.materials.append(material("ball", 2.0, (0.9, 0.2, 0.1), (0.1, 0.3, 0.9)))
for f, x in ((1, -0.8), (2, -0.6), (3, -0.4), (4, -0.2)):
    ball.location.x = x; ball.keyframe_insert("location", frame=f)
bpy.ops.mesh.primitive_cube_add(size=0.8, location=(1.0, 0.5, 0.6), rotation=(0, 0, 0.5))
cube = bpy.context.object; cube.name = "Cube"; cube.data.materials.append(material("cube", 3.0, (0.2, 0.7, 0.2), (0.8, 0.8, 0.2)))
sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN")); s.collection.objects.link(sun)
sun.rotation_euler = (0.6, 0.2, 0.3); sun.data.energy = 3.0
world = bpy.data.worlds.new("World"); s.world = world
bg = world.node_tree.nodes["Background"]; bg.inputs["Color"].default_value = (0.4, 0.5, 0.6, 1)
cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera")); s.collection.objects.link(cam); s.camera = cam
# frames 1-3: truck along +x, rise along +z and pan right; frame 3 -> 4: pan only (a pure rotation)
for f, x, z, yaw in ((1, 0.0, 1.0, 0.0), (2, 0.15, 1.12, -1.0), (3, 0.3, 1.24, -2.0), (4, 0.3, 1.24, -3.5)):
    cam.location = (x, -6.0, z); cam.rotation_euler = (math.pi / 2, 0, math.radians(yaw))
    cam.keyframe_insert("location", frame=f); cam.keyframe_insert("rotation_euler", frame=f)
bpy.ops.wm.save_as_mainfile(filepath=out_blend)
cam.data.type = "ORTHO"
bpy.ops.wm.save_as_mainfile(filepath=out_blend.replace(".blend", "_ortho.blend"), copy=True)
cam.data.type = "PERSP"

# What a user might render by mistake, saved as they would (render with write_still):
im = s.render.image_settings; im.media_type = "MULTI_LAYER_IMAGE"; im.color_depth = "32"
vl = s.view_layers[0]
vl.use_pass_z = True; vl.use_pass_vector = True; vl.cycles.denoising_store_passes = True
s.cycles.samples = 1; s.cycles.use_denoising = False
# (1) motion blur on: Cycles leaves the Vector pass out
s.render.use_motion_blur = True
for f in (1, 2):
    s.frame_set(f); s.render.filepath = f"{mb_dir}/frame_{f:04d}.exr"; bpy.ops.render.render(write_still=True)
# (2) frame 2 at another resolution
s.render.use_motion_blur = False
s.frame_set(1); s.render.filepath = f"{small_dir}/frame_0001.exr"; bpy.ops.render.render(write_still=True)
s.render.resolution_x, s.render.resolution_y = 32, 18
s.frame_set(2); s.render.filepath = f"{small_dir}/frame_0002.exr"; bpy.ops.render.render(write_still=True)
'''


def _env():
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONNOUSERSITE": "1"}
    env.pop("PYTHONPATH", None)
    return env


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Build the .blend (+ the user-error EXRs), render it with ``fovden render --blend`` keeping the
    raw EXRs, and return the paths."""
    from fovden.cli import main

    root = tmp_path_factory.mktemp("blender")
    blend, mb, small = root / "scene.blend", root / "mb", root / "small"
    script = root / "build_scene.py"
    script.write_text(SCENE_SCRIPT)
    r = subprocess.run(["nice", "-n", "19", BLENDER_PYTHON, str(script), str(blend), str(mb), str(small)],
                       capture_output=True, text=True, env=_env(), timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    seq, raw = root / "seq", root / "raw"
    rc = main(["render", "--blend", str(blend), "--frames", f"{FRAMES[0]}:{FRAMES[1]}", "--spp", "1",
               "--reference-spp", "16", "--width", str(W), "--height", str(H), "--threads", "1",
               "--out", str(seq), "--keep-exr", str(raw), "--quiet"])
    assert rc == 0
    return {"root": root, "blend": blend, "seq": seq, "raw": raw, "mb": mb, "small": small}


@pytest.fixture(scope="module")
def seq(scene):
    from fovden.sequence import open_sequence

    return open_sequence(scene["seq"])


def test_render_blend_writes_a_valid_sequence(scene, seq, capsys):
    from fovden.cli import main

    assert main(["info", str(scene["seq"])]) == 0
    assert (seq.width, seq.height, len(seq)) == (W, H, FRAMES[1] - FRAMES[0] + 1)
    assert seq.has_reference
    meta = json.loads((scene["seq"] / "sequence.json").read_text())
    assert meta["spp"] == 1 and meta["reference_spp"] == 16 and meta["fps"] == 24
    assert meta["fov_x_deg"] == pytest.approx(2 * np.degrees(np.arctan(18 / 50)), abs=1e-3)  # 50 mm lens, 36 mm sensor
    assert all("camera_to_world" in f for f in meta["frames"])
    f = seq.read_frame(1)
    assert f.sanitized_total == 0
    mean = float(f.reference.mean())
    assert float((f.color - f.reference).abs().mean()) > 0.01 * mean     # independent noise at 1 spp ...
    assert abs(float(f.color.mean()) - mean) < 0.03 * mean               # ... of the same image
    assert float((f.reference - seq.read_frame(1).reference).abs().max()) == 0


def test_plane_facing_the_camera(seq):
    """Frame 0: the camera looks straight at the wall: normal (0, 0, 1), view depth 9 everywhere on it
    (the Z pass is view depth: a ray distance would grow towards the edges), sky on both sides."""
    f = seq.read_frame(0)
    depth = f.depth[0, 0]
    wall = (depth - (WALL_Y - CAM_Y)).abs() < 0.05
    assert float(wall.float().mean()) > 0.3
    n = f.normal[0][:, wall]
    assert n.mean(1).tolist() == pytest.approx([0, 0, 1], abs=2e-3)
    assert float((n - torch.tensor([0.0, 0, 1])[:, None]).abs().max()) < 4e-3
    # the constant depth covers pixels far off-axis, where a ray length (Denoising Depth's kind of
    # value) would exceed 9.2: the 0.05 tolerance above tells the two apart
    from fovden.blender.cycles import pixel_rays

    rays = torch.from_numpy(pixel_rays(W, H, seq.info.fov_x_deg)).norm(dim=-1)
    assert float((WALL_Y - CAM_Y) * rays[wall].max()) > 9.2
    sky = depth == 0
    assert 0.1 < float(sky.float().mean()) < 0.6
    assert float(f.normal[0][:, sky].abs().max()) == 0 and float(f.albedo[0][:, sky].abs().max()) == 0
    for t in range(len(seq)):   # surface normals face the camera (smooth shading: to a few degrees at silhouettes)
        g = seq.read_frame(t)
        assert torch.all(g.normal[0, 2][g.depth[0, 0] > 0] > -0.05)
    assert float(f.motion.abs().max()) == 0                     # frame 0 carries zeros


def _warp_errors(seq, t):
    from fovden.warp import backward_warp, validity_mask

    a, b = seq.read_frame(t - 1), seq.read_frame(t)
    valid = validity_mask(b.motion, b.depth, b.normal, a.depth, a.normal) * (b.depth > 0)
    warped = backward_warp(a.albedo, b.motion)
    err = lambda x: float(((x - b.albedo).abs().sum(1, keepdim=True) * valid).sum() / valid.sum())  # noqa: E731
    return err(warped), err(a.albedo), float(valid.mean()), b.motion


@pytest.mark.parametrize("t", [1, 2, 3])
def test_warp_reproduces_the_next_frame(seq, t):
    """Warping frame t-1's noise-free albedo by frame t's motion reproduces frame t outside
    disocclusions (as the Mitsuba data does in tests/test_render.py)."""
    warped, unwarped, valid, motion = _warp_errors(seq, t)
    assert valid > 0.4
    assert float(motion.norm(dim=1).mean()) > 1.5               # the content moves by pixels
    assert warped < 0.15 * unwarped, (warped, unwarped)


def test_warp_with_cycles_raw_vector_sign_fails(seq):
    """The y flip is needed: Cycles' raw Vector (y up) warps worse than not warping at all would
    suggest; ours (y down) is far better. Guards against losing the flip."""
    from fovden.warp import backward_warp, validity_mask

    a, b = seq.read_frame(1), seq.read_frame(2)
    raw = b.motion * torch.tensor([1.0, -1.0]).view(1, 2, 1, 1)
    valid = validity_mask(b.motion, b.depth, b.normal, a.depth, a.normal) * (b.depth > 0)
    err = lambda m: float(((backward_warp(a.albedo, m) - b.albedo).abs().sum(1, keepdim=True) * valid).sum() / valid.sum())  # noqa: E731
    assert err(b.motion) < 0.3 * err(raw)


def test_camera_json_reproduces_cycles_motion(scene, seq):
    """Frame 3 -> 4 is a pure pan: Cycles' Vector on static surfaces must equal the rotation-only motion
    computed from the camera JSON (matrices + field of view), which is what the sky pixels get."""
    from fovden.blender.cycles import Camera, read_camera_json, sky_motion

    cams = read_camera_json(scene["raw"] / "camera.json")
    assert sorted(cams) == [1, 2, 3, 4]
    f = seq.read_frame(3)
    expected = torch.from_numpy(sky_motion(cams[4], cams[3], W, H)).permute(2, 0, 1)
    static = f.depth[0, 0] > 7.5            # the wall (the ball and the cube are nearer than 7)
    assert float(static.float().mean()) > 0.2
    diff = (f.motion[0] - expected)[:, static]
    assert float(expected.norm(dim=0).mean()) > 1.5
    assert float(diff.abs().max()) < 0.05, float(diff.abs().max())
    sky = f.depth[0, 0] == 0
    assert torch.allclose(f.motion[0][:, sky], expected[:, sky])
    # the stored matrices: Blender's camera space is OpenGL's; the camera looks along +y at frame 1
    meta = json.loads((scene["seq"] / "sequence.json").read_text())
    m0 = np.array(meta["frames"][0]["camera_to_world"])
    assert (m0[:3, :3] @ [0, 0, -1]).tolist() == pytest.approx([0, 1, 0], abs=1e-6)
    assert m0[:3, 3].tolist() == pytest.approx([0, CAM_Y, 1.0], abs=1e-6)
    assert isinstance(cams[1], Camera)


def test_import_cycles_matches_render_blend(scene, seq, tmp_path):
    """fovden import cycles on the kept EXRs gives the sequence render --blend wrote; the plain form
    (every pass from one EXR per frame) is valid too."""
    from fovden.cli import main
    from fovden.sequence import open_sequence

    raw = scene["raw"]
    out = tmp_path / "imported"
    assert main(["import", "cycles", str(raw / "color"), "--gbuffer-dir", str(raw / "gbuffer"),
                 "--reference-dir", str(raw / "reference"), "--camera", str(raw / "camera.json"),
                 "--out", str(out)]) == 0
    other = open_sequence(out)
    for t in range(len(seq)):
        a, b = seq.read_frame(t), other.read_frame(t)
        for layer in ("color", "albedo", "normal", "depth", "motion", "reference"):
            assert torch.equal(a.layers[layer], b.layers[layer]), (t, layer)
    plain = tmp_path / "plain"
    assert main(["import", "cycles", str(raw / "gbuffer"), "--out", str(plain)]) == 0
    assert main(["info", str(plain)]) == 0
    p = open_sequence(plain)
    assert torch.equal(p.read_frame(2).normal, seq.read_frame(2).normal)
    assert json.loads((plain / "sequence.json").read_text())["spp"] == 4    # the G-buffer pass's samples


def test_user_errors_are_one_line(scene, tmp_path, capsys):
    from fovden.cli import main

    rc = main(["import", "cycles", str(scene["mb"]), "--out", str(tmp_path / "a")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "'Vector' pass" in err and "Motion Blur" in err, err
    rc = main(["import", "cycles", str(scene["small"]), "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "32x18" in err and "Resolution" in err and "frame_0002.exr" in err, err
    # EXRs without the denoising data passes (the reference pass renders Combined only)
    rc = main(["import", "cycles", str(scene["raw"] / "reference"), "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "'Denoising Albedo' pass" in err and "Denoising Data" in err, err
    # a gap in the frame numbers
    gap = tmp_path / "gap"
    gap.mkdir()
    for n in (1, 3):
        shutil.copy(scene["raw"] / "gbuffer" / f"frame_{n:04d}.exr", gap)
    rc = main(["import", "cycles", str(gap), "--out", str(tmp_path / "d")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "consecutive" in err and "Step" in err, err
    rc = main(["render", "--blend", str(tmp_path / "missing.blend"), "--out", str(tmp_path / "e")])
    assert rc == 2 and "missing.blend" in capsys.readouterr().err
    # the worker's own checks come back as one line too
    rc = main(["render", "--blend", str(scene["root"] / "scene_ortho.blend"), "--frames", "1:1",
               "--width", "16", "--height", "9", "--threads", "1", "--out", str(tmp_path / "f"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "Lens > Type must be Perspective" in err, err
    rc = main(["render", "--blend", str(scene["blend"]), "--frames", "3", "--out", str(tmp_path / "g")])
    assert rc == 2 and "A:B" in capsys.readouterr().err


def test_denoise_a_cycles_sequence(scene, tmp_path):
    """The end of docs/blender.md: fovden denoise (shipped weights) runs on the Cycles sequence."""
    from fovden.cli import main

    out = tmp_path / "den"
    assert main(["denoise", str(scene["seq"]), "--out", str(out)]) == 0
    assert any(out.iterdir())
