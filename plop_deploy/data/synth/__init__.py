"""Synthetic driving data: procedural roads, IDM traffic, lidar and camera, written as drive logs.

``synthesize(out, scenes, seed)`` writes ``out/logs/<scene_id>/`` (see :mod:`plop_runtime.logs`).
Modules: ``roads`` (layouts and lane graph), ``traffic`` (vehicles, junction rules, parking,
pedestrians), ``sensors`` (lidar ray casting, camera rendering with exact labels), ``palette``
(colour <-> class table), ``generator`` (scenes and logs).
"""

from .generator import GENERATOR_VERSION, scene_id, simulate_scene, synthesize, write_scene
from .roads import LAYOUTS

__all__ = ["GENERATOR_VERSION", "LAYOUTS", "scene_id", "simulate_scene", "synthesize", "write_scene"]
