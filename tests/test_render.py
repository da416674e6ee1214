"""Tests of ``fovden.render``: motion vectors, G-buffer, seeds, resume, CLI (32 px, few spp)."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

pytest.importorskip("mitsuba")

from fovden.render.animation import CameraPath, PinholeCamera, RigidMotion, px_to_world, scaling, translation  # noqa: E402
from fovden.render.backend import select_variant  # noqa: E402
from fovden.render.renderer import (RenderConfig, frame_seed, parse_shard, render_sequence,  # noqa: E402
                                    sequence_plan)
from fovden.render.scenes import (METALS, SceneObject, SceneSpec, conductor_f0, cornell_scene,  # noqa: E402
                                  procedural_scene, _twosided)
from fovden.render.textures import TextureSpec, periodic_noise, stripes  # noqa: E402
from fovden.errors import RenderError  # noqa: E402
from fovden.sequence import open_sequence  # noqa: E402
from fovden.warp import backward_warp, validity_mask  # noqa: E402

W = 32
WALL_Z, CAM_Z, FOV = -3.0, 5.0, 45.0
WALL_RGB = (0.3, 0.5, 0.7)
SPEED = 4.0   # px/frame


@pytest.fixture(scope="module", autouse=True)
def variant():
    return select_variant()


def _smooth_scene(cam_kind: str, cam_speed: float, obj_speed: float, wall: bool = True) -> SceneSpec:
    """A textured wall at z = -3 and a textured sphere (radius 0.8) at the origin; camera at z = 5.

    Textures are smooth at 32 px, so bilinear warping of the albedo is accurate where motion is right.
    """
    rng = np.random.default_rng(0)
    noise = np.repeat(periodic_noise(64, rng, 2, 2)[..., None], 3, -1).astype(np.float32) * 0.8 + 0.1
    objs = []
    if wall:
        objs.append(SceneObject("wall", {"type": "rectangle"}, translation([0, 0, WALL_Z]) @ scaling([4, 4, 1]),
                                _twosided({"type": "diffuse", "reflectance": TextureSpec(noise)})))
    v = px_to_world(obj_speed, CAM_Z, FOV, W)
    objs.append(SceneObject("ball", {"type": "sphere"}, scaling(0.8),
                            _twosided({"type": "diffuse", "reflectance": TextureSpec(
                                stripes(64, 2, 1, 1.0, [0.9, 0.2, 0.1], [0.1, 0.3, 0.9]))}),
                            motion=RigidMotion(velocity=(v, 0.3 * v, 0), axis=(0, 1, 0), spin=v / 0.8)))
    cam = CameraPath((0, 0, CAM_Z), (0, 0, 0), FOV, cam_kind, cam_speed, W)
    env = {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
    return SceneSpec("test", cam, objs, env)


def _render(spec, path, frames=3, ref=0, seed=1):
    return render_sequence(spec, path, RenderConfig(W, W, frames, 1, ref), seed=seed, progress=False)


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    root = tmp_path_factory.mktemp("render")
    cases = {"camera": ("truck", SPEED, 0.0, True), "orbit": ("orbit", 2 * SPEED, 0.0, True),
             "object": ("still", 0.0, SPEED, True), "pan_sky": ("pan", SPEED, 0.0, False)}
    out = {}
    for name, (kind, cs, os_, wall) in cases.items():
        _render(_smooth_scene(kind, cs, os_, wall), root / name)
        out[name] = open_sequence(root / name)
    return out


def _warp_errors(seq, t, region=None):
    """Mean |albedo_t - warp(albedo_{t-1})| and |albedo_t - albedo_{t-1}| over valid pixels."""
    a, b = seq.read_frame(t - 1), seq.read_frame(t)
    valid = validity_mask(b.motion, b.depth, b.normal, a.depth, a.normal)
    if region is not None:
        valid = valid * region
    warped = backward_warp(a.albedo, b.motion)
    err = lambda x: float(((x - b.albedo).abs().sum(1, keepdim=True) * valid).sum() / valid.sum())  # noqa: E731
    return err(warped), err(a.albedo), float(valid.mean()), b.motion


@pytest.mark.parametrize("case", ["camera", "orbit"])
def test_motion_vectors_camera(sequences, case):
    for t in (1, 2):
        warped, unwarped, valid, motion = _warp_errors(sequences[case], t)
        assert valid > 0.6
        assert float(motion.norm(dim=1).mean()) > 2.0           # several px per frame
        assert warped < 0.15 * unwarped, (warped, unwarped)


def test_motion_vectors_object(sequences):
    seq = sequences["object"]
    for t in (1, 2):
        ball = (seq.read_frame(t).depth < CAM_Z - WALL_Z - 0.5).float()   # pixels on the moving sphere
        warped, unwarped, valid, motion = _warp_errors(seq, t, region=ball)
        assert float((motion.norm(dim=1, keepdim=True) * ball).sum() / ball.sum()) > 2.0
        assert warped < 0.15 * unwarped, (warped, unwarped)
        wall = 1 - ball
        assert float((motion.abs() * wall).max()) < 1e-4            # still camera: the wall does not move


def test_escaped_rays_move_with_the_camera_rotation(sequences):
    """A pan is a pure rotation: motion is independent of depth, so it is smooth across silhouettes."""
    f = sequences["pan_sky"].read_frame(1)
    sky = f.depth[0, 0] == 0
    assert 0.2 < float(sky.float().mean()) < 0.9
    m = f.motion[0]
    assert float(m.norm(dim=0).min()) > 3.0
    assert float((m[:, :, 1:] - m[:, :, :-1]).abs().max()) < 0.1
    assert float((m[:, 1:, :] - m[:, :-1, :]).abs().max()) < 0.1


def test_gbuffer_wall_and_metal(tmp_path):
    """A wall facing the camera: normal (0,0,1), depth = 8, albedo = its reflectance; a gold sphere: albedo F0."""
    eta, k = METALS["Au"]
    wall = SceneObject("wall", {"type": "rectangle"}, translation([0, 0, WALL_Z]) @ scaling([4, 4, 1]),
                       _twosided({"type": "diffuse", "reflectance": {"type": "rgb", "value": list(WALL_RGB)}}))
    f0 = tuple(conductor_f0(eta, k))
    gold = SceneObject("gold", {"type": "sphere"}, translation([1.0, 0, 0]) @ scaling(0.5),
                       {"type": "conductor", "eta": {"type": "rgb", "value": list(eta)},
                        "k": {"type": "rgb", "value": list(k)}}, albedo=f0)
    spec = SceneSpec("gbuf", CameraPath((0, 0, CAM_Z), (0, 0, 0), FOV), [wall, gold],
                     {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}})
    _render(spec, tmp_path / "g", frames=1, ref=4)
    f = open_sequence(tmp_path / "g").read_frame(0)
    cam = PinholeCamera(spec.camera.camera_to_world(0), FOV, W, W)
    (u, v), _ = cam.project(np.array([-1.0, 1.0, WALL_Z]))       # a wall point off the sphere
    i, j = int(u), int(v)
    assert f.depth[0, 0, j, i].item() == pytest.approx(CAM_Z - WALL_Z, abs=1e-4)
    assert f.normal[0, :, j, i].tolist() == pytest.approx([0, 0, 1], abs=2e-3)
    assert f.albedo[0, :, j, i].tolist() == pytest.approx(WALL_RGB, abs=2e-3)
    (u, v), _ = cam.project(np.array([1.0, 0.0, 0.5]))           # front of the gold sphere
    i, j = int(u), int(v)
    assert f.albedo[0, :, j, i].tolist() == pytest.approx(f0, abs=3e-3)
    assert f.normal[0, 2, j, i].item() > 0.9
    assert f.depth[0, 0, j, i].item() == pytest.approx(CAM_Z - 0.5, abs=0.1)
    assert torch.all(f.normal[0, 2] >= -1e-3)                       # every normal faces the camera
    assert torch.allclose(f.motion, torch.zeros_like(f.motion))      # frame 0 carries zeros
    assert not torch.equal(f.color, f.reference)                     # independent passes


def test_seeds_are_distinct():
    seeds = {frame_seed(s, t, p, k) for s in (0, 1) for t in range(4) for p in ("color", "reference") for k in (0, 1)}
    assert len(seeds) == 2 * 4 * 2 * 2


def test_procedural_is_reproducible(tmp_path):
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        _render(procedural_scene(seed, W), tmp_path / name, frames=2, ref=2, seed=seed)
    a, b, c = (open_sequence(tmp_path / n).read_frame(1) for n in "abc")
    for layer in ("color", "albedo", "normal", "depth", "motion", "reference"):
        assert torch.equal(a.layers[layer], b.layers[layer]), layer
    assert not torch.equal(a.albedo, c.albedo)
    assert procedural_scene(7, W).summary == procedural_scene(7, W).summary


def test_resume_skips_finished_frames(tmp_path):
    spec = cornell_scene(W, camera_motion="orbit", camera_speed=2.0)
    out = tmp_path / "c"
    first = _render(spec, out, frames=3, ref=2)
    assert first.rendered == [0, 1, 2]
    stamp = os.stat(out / "frame_0000.exr").st_mtime_ns
    os.remove(out / "frame_0002.exr")
    again = _render(spec, out, frames=3, ref=2)
    assert again.skipped == [0, 1] and again.rendered == [2]
    assert os.stat(out / "frame_0000.exr").st_mtime_ns == stamp
    seq = open_sequence(out)
    assert len(seq) == 3 and seq.info.camera_to_world[2] is not None


def test_shards_and_plan(tmp_path):
    plan = sequence_plan(tmp_path, 1000, 5, (1, 2))
    assert [s for s, _ in plan] == [1001, 1003]
    assert plan[0][1] == tmp_path / "seq_1001"
    assert sequence_plan(tmp_path, 3, 1) == [(3, tmp_path)]
    with pytest.raises(RenderError):
        parse_shard("2/2")


def test_cli_scene_file_and_errors(tmp_path, capsys):
    from fovden.cli import main

    assert main(["render", "--scene-file", str(tmp_path / "nope.xml"), "--out", str(tmp_path / "o")]) == 2
    assert "nope.xml" in capsys.readouterr().err
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene version='3.0.0'><shape type='no_such_shape'/></scene>")
    assert main(["render", "--scene-file", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "bad.xml" in capsys.readouterr().err
    xml = tmp_path / "user.xml"
    xml.write_text("""<scene version="3.0.0">
      <sensor type="perspective"><float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
      </sensor>
      <emitter type="constant"><rgb name="radiance" value="1.0"/></emitter>
      <shape type="sphere"><bsdf type="diffuse"/></shape>
    </scene>""")
    out = tmp_path / "user"
    assert main(["render", "--scene-file", str(xml), "--frames", "2", "--width", "16", "--height", "16",
                 "--reference-spp", "2", "--out", str(out), "--quiet"]) == 0
    f = open_sequence(out).read_frame(1)
    assert f.depth[0, 0, 8, 8].item() == pytest.approx(3.0, abs=0.05)   # sphere front at z = 1
    assert float(f.motion.abs().max()) > 0.5                              # orbiting camera
    assert xml.read_text().startswith("<scene")                           # input untouched


def _wall_truck_render(tmp_path, variant: str | None, speed: float):
    """Frame 1 of a camera trucking past a flat wall of colour WALL_RGB that fills the view (12 px)."""
    wall = SceneObject("wall", {"type": "rectangle"}, translation([0, 0, WALL_Z]) @ scaling([6, 6, 1]),
                       _twosided({"type": "diffuse", "reflectance": {"type": "rgb", "value": list(WALL_RGB)}}))
    spec = SceneSpec("wall", CameraPath((0, 0, CAM_Z), (0, 0, 0), FOV, "truck", speed, 12), [wall],
                     {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}})
    out = tmp_path / (variant or "default")
    render_sequence(spec, out, RenderConfig(12, 12, 2, 1, 0, variant=variant), progress=False)
    return spec, open_sequence(out).read_frame(1)


@pytest.mark.parametrize("which", ["scalar_rgb", "selected"])
def test_gbuffer_and_motion_known_answer_per_variant(tmp_path, variant, which):
    """Every backend renders the closed-form G-buffer of a fronto-parallel wall and a trucking camera.

    The camera moves sideways by ``speed`` px/frame measured at the target's distance (5), so the
    wall at distance 8 moves ``speed * 5 / 8`` px/frame, the same at every pixel (pinhole
    projection of a plane parallel to the image); the camera moves right, so the content moves
    left and the backward motion (previous minus current position) is ``+speed * 5 / 8`` in x.
    """
    import mitsuba as mi

    if which == "scalar_rgb" and "scalar_rgb" not in mi.variants():
        pytest.skip("no scalar_rgb variant")
    if which == "selected" and variant == "scalar_rgb":
        pytest.skip("the selected variant is scalar_rgb (no LLVM/CUDA): covered by the scalar case")
    speed = 2.0
    try:
        spec, f = _wall_truck_render(tmp_path, "scalar_rgb" if which == "scalar_rgb" else None, speed)
    finally:
        select_variant(variant)
    shift = speed * (CAM_Z - 0.0) / (CAM_Z - WALL_Z)                                   # 1.25 px
    assert torch.allclose(f.depth, torch.full_like(f.depth, CAM_Z - WALL_Z), atol=1e-3)
    assert torch.allclose(f.normal, torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand_as(f.normal), atol=2e-3)
    assert torch.allclose(f.albedo, torch.tensor(WALL_RGB).view(1, 3, 1, 1).expand_as(f.albedo), atol=2e-3)
    assert torch.allclose(f.motion[:, 0], torch.full_like(f.motion[:, 0], shift), atol=2e-3)
    assert torch.allclose(f.motion[:, 1], torch.zeros_like(f.motion[:, 1]), atol=2e-3)
    # the same shift from the renderer-independent pinhole model of the two cameras
    point = np.array([0.3, -0.2, WALL_Z])
    (u1, v1), _ = PinholeCamera(spec.camera.camera_to_world(1), FOV, 12, 12).project(point)
    (u0, v0), _ = PinholeCamera(spec.camera.camera_to_world(0), FOV, 12, 12).project(point)
    assert (u0 - u1, v0 - v1) == pytest.approx((shift, 0.0), abs=1e-9)


def test_scalar_variant_matches_llvm(tmp_path, variant):
    """The slow scalar fallback produces the same G-buffer and motion (object + camera motion)."""
    import mitsuba as mi

    if "scalar_rgb" not in mi.variants():
        pytest.skip("no scalar_rgb variant")
    if variant == "scalar_rgb":
        pytest.skip("no LLVM/CUDA variant to compare the scalar one with (the known-answer test covers it)")
    spec = cornell_scene(12, camera_motion="truck", camera_speed=2.0, object_speed=3.0, textured=True)
    cfg = RenderConfig(12, 12, 2, 1, 0)
    try:
        render_sequence(spec, tmp_path / "s", RenderConfig(12, 12, 2, 1, 0, variant="scalar_rgb"), progress=False)
    finally:
        select_variant(variant)
    render_sequence(spec, tmp_path / "j", cfg, progress=False)
    a, b = open_sequence(tmp_path / "s").read_frame(1), open_sequence(tmp_path / "j").read_frame(1)
    assert float(b.motion.abs().max()) > 1.0
    for layer in ("motion", "depth", "normal", "albedo"):
        assert torch.allclose(a.layers[layer], b.layers[layer], atol=1e-3), layer
