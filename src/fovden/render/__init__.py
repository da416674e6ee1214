"""Mitsuba 3 sequence renderer: scenes, camera/object animation, G-buffer, motion vectors.

Modules: :mod:`.backend` (variant selection), :mod:`.animation` (camera paths, rigid motion,
pinhole projection), :mod:`.textures` / :mod:`.meshes` (procedural content), :mod:`.scenes`
(procedural, Cornell box, user XML), :mod:`.gbuffer` (AOV pass, motion vectors),
:mod:`.renderer` (the per-frame loop, ``--count`` / ``--shard``). Mitsuba is imported lazily.
"""

from .animation import CAMERA_MOTIONS, CameraPath, PinholeCamera, RigidMotion
from .renderer import RenderConfig, SequenceResult, render_many, render_sequence, sequence_plan
from .scenes import ProceduralConfig, SceneObject, SceneSpec, cornell_scene, procedural_scene, xml_scene

__all__ = ["CAMERA_MOTIONS", "CameraPath", "PinholeCamera", "RigidMotion", "RenderConfig", "SequenceResult",
           "render_many", "render_sequence", "sequence_plan", "ProceduralConfig", "SceneObject", "SceneSpec",
           "cornell_scene", "procedural_scene", "xml_scene"]
