"""The interactive 3-D scene (viser): drag a force, watch MPCu's ascent, compare MuJoCo with the model."""

from app.scene.catalog import ModelCatalog, ModelLoadError
from app.scene.server import SceneServer

__all__ = ["ModelCatalog", "ModelLoadError", "SceneServer"]
