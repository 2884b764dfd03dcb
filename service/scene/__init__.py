"""The scene model (support, up, region of interest, object instances) of one frame."""

from service.scene.model import Instance, Scene, SceneParams, build_scene, complete_scene

__all__ = ["Instance", "Scene", "SceneParams", "build_scene", "complete_scene"]
