"""texrelief: batched relief-mapping renderer in PyTorch (see SCENE.md for the conventions)."""
from ._checks import MapError, SceneError, TexreliefError
from .allocator import tune_allocator
from .cameras import Cameras
from .gbuffer import GBuffer
from .materials import Material, read_image
from .raster import Fragments, rasterize
from .render import RenderResult, render
from .scene import Light, Parallax, Phong, Scene, Shadows, load_scene, scene_from_dict, scene_to_dict

__version__ = "0.1.0"

__all__ = ["Cameras", "Fragments", "GBuffer", "Light", "MapError", "Material", "Parallax", "Phong", "RenderResult",
           "Scene", "SceneError", "Shadows", "TexreliefError", "load_scene", "rasterize", "read_image", "render",
           "scene_from_dict", "scene_to_dict", "tune_allocator", "__version__"]
