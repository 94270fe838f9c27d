"""Lit PBR renders with pyrender: the pictures a person looks at (previews, turntables).

The Embree ray caster (`stages.geometry.raycast`) stays the G-buffer and back-projection engine;
this module draws a textured mesh as a glTF viewer would: its metallic-roughness material (base
colour, and metallic / roughness when given) under a fixed studio rig (a key light above the
camera, a fill from the other side, a rim from behind, and six dim lights from the axes with an
ambient term as an environment-like fill), offscreen and headless through EGL (Mesa's software
rasteriser where there is no GPU, the GPU's EGL where there is one). Cameras are
`stages.geometry.cameras.Camera` values, the convention the ray caster uses (OpenGL: looking
down -Z, +Y up, vertical field of view), so a pyrender depth and an Embree depth of one camera
agree (`tests/geometry/test_lit.py`).

`start_pyrender` is the one place that knows what pyrender 0.1.45 needs on this stack: the EGL
platform chosen before OpenGL loads, the `np.infty` name numpy 2 removed, room for all nine
lights of the rig (pyrender draws at most `MAX_N_LIGHTS`, 4, directional lights, and with more
the 4 nearest the mesh: 4 of the 6 dome lights, ties broken in an order that changes from scene
to scene), and a clear error naming the Debian packages when no EGL context starts.
"""

from __future__ import annotations

import math
import os
from functools import cache
from typing import Any

import numpy as np

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh

# Debian packages that give pyrender a headless EGL context without a GPU.
EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2"
# The studio rig in the camera frame: (direction the light travels towards, intensity). With
# all nine lights drawn a matte 0.5 grey spans about 85-195 of 255 and a 0.9 white stays
# below 250: the key models the shape, nothing a texture shows is clipped.
_RIG = (((-0.45, -0.6, -1.0), 2.6),   # key, from above right of the camera
        ((0.8, -0.15, -0.6), 0.7),    # fill, from the left
        ((0.1, -0.35, 1.0), 1.0))     # rim, from behind
_DOME = 0.15  # intensity of each of the six axis lights (fixed in the world frame)
_DOME_AXES = np.vstack([np.eye(3), -np.eye(3)])
_LIGHTS = len(_RIG) + len(_DOME_AXES)  # directional lights in every scene, all drawn
_AMBIENT = 0.08
_BACKGROUND = 0.03


class RenderError(RuntimeError):
    """pyrender could not start (no EGL, or a missing system library)."""


@cache
def start_pyrender() -> Any:
    """The pyrender module, ready for offscreen rendering, or RenderError naming the fix."""
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if not hasattr(np, "infty"):  # pyrender 0.1.45 still uses the alias numpy 2 removed
        np.infty = np.inf
    try:
        import pyrender

        pyrender.OffscreenRenderer(8, 8).delete()
    except Exception as exc:  # any failure to load OpenGL or start EGL means the same fix
        raise RenderError(
            f"pyrender cannot start an offscreen OpenGL context ({type(exc).__name__}: "
            f"{str(exc).strip() or 'no detail'}; PYOPENGL_PLATFORM="
            f"{os.environ.get('PYOPENGL_PLATFORM')}): install Mesa's EGL with "
            f"`apt-get install {EGL_PACKAGES}` (or the GPU driver's EGL)"
        ) from None
    # A renderer sizes its shaders' light arrays by this module constant when it compiles them
    # (at its first render), so every renderer made from here on draws every light of the rig.
    pyrender.renderer.MAX_N_LIGHTS = max(pyrender.renderer.MAX_N_LIGHTS, _LIGHTS)
    return pyrender


def camera_pose(camera: Camera) -> np.ndarray:
    """(4, 4) camera-to-world matrix of `camera` (pyrender's pose convention, OpenGL's)."""
    return np.linalg.inv(camera.view_matrix())


class LitRenderer:
    """Offscreen lit renders of one mesh, reusing one GL context and scene (cameras may differ
    in image size; `set_texture` swaps the textures drawn without a new context).

    mesh     : the mesh (its UVs carry the textures; its normal map is not drawn)
    albedo   : (T, T, 3) float linear base colour in [0, 1]
    material : optional (T, T, 3) float packed (metallic, roughness, 0), as `complete` writes it;
               without it the surface is a dielectric of roughness `roughness`
    """

    def __init__(self, mesh: Mesh, albedo: np.ndarray, material: np.ndarray | None = None,
                 roughness: float = 0.6):
        pyrender = start_pyrender()
        self._pyrender = pyrender
        self._mesh = mesh
        self._roughness = roughness
        self._scene = pyrender.Scene(ambient_light=np.full(3, _AMBIENT),
                                     bg_color=np.array([*(3 * [_BACKGROUND]), 0.0]))
        self._textured = None
        self.set_texture(albedo, material)
        for axis in _DOME_AXES:
            self._scene.add(pyrender.DirectionalLight(intensity=_DOME), pose=_towards(axis))
        self._rig = [self._scene.add(pyrender.DirectionalLight(intensity=i)) for _, i in _RIG]
        self._camera = None
        self._renderer = None  # one GL context per scene (pyrender binds meshes to it)

    def set_texture(self, albedo: np.ndarray, material: np.ndarray | None = None) -> None:
        """Draw the mesh with these textures from now on (same arguments as the constructor's);
        the next render uploads them to the same GL context and frees the previous ones."""
        import trimesh
        from PIL import Image

        from stages.figures import to_display

        albedo = np.asarray(albedo, dtype=np.float32)
        if albedo.ndim != 3 or albedo.shape[2] != 3 or not np.isfinite(albedo).all():
            raise ValueError(f"albedo must be a finite (T, T, 3) image, got {albedo.shape}")
        base = Image.fromarray(to_display(np.clip(albedo, 0.0, 1.0), "color"))
        maps: dict[str, Any] = {"baseColorTexture": base, "metallicFactor": 0.0,
                                "roughnessFactor": self._roughness}
        if material is not None:
            gltf = gltf_metallic_roughness(np.clip(np.asarray(material, np.float32), 0.0, 1.0))
            maps.update(metallicRoughnessTexture=Image.fromarray(
                np.round(gltf * 255).astype(np.uint8)), metallicFactor=1.0, roughnessFactor=1.0)
        mesh = self._mesh
        visual = trimesh.visual.TextureVisuals(
            uv=mesh.uv, material=trimesh.visual.material.PBRMaterial(**maps))
        tri = trimesh.Trimesh(mesh.vertices, mesh.faces, visual=visual, process=False)
        if self._textured is not None:
            self._scene.remove_node(self._textured)
        self._textured = self._scene.add(self._pyrender.Mesh.from_trimesh(tri, smooth=True))

    def render(self, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 display colour (over a dark background) and (H, W) float32 depth
        along -Z (inf off the mesh) seen by `camera`; the rig follows the camera."""
        pose = camera_pose(camera)
        if self._camera is not None:
            self._scene.remove_node(self._camera)
        near = 0.01
        self._camera = self._scene.add(self._pyrender.PerspectiveCamera(
            yfov=camera.fov_y, aspectRatio=camera.width / camera.height, znear=near,
            zfar=100.0), pose=pose)
        for node, (direction, _) in zip(self._rig, _RIG, strict=True):
            self._scene.set_pose(node, pose @ _towards(np.array(direction, float)))
        if self._renderer is None:
            self._renderer = self._pyrender.OffscreenRenderer(camera.width, camera.height)
        self._renderer.viewport_width, self._renderer.viewport_height = camera.width, camera.height
        colour, depth = self._renderer.render(self._scene)
        depth = np.where(depth > 0, depth, np.inf).astype(np.float32)
        return np.ascontiguousarray(colour[..., :3]), depth

    def close(self) -> None:
        """Free the GL context (also done when the renderer is garbage-collected)."""
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self) -> LitRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def orbit_cameras(frames: int, size: int = 256, elevation_deg: float = 20.0,
                  fov_deg: float = 40.0) -> list[Camera]:
    """`frames` cameras around +Y at one elevation, each framing the unit cube."""
    distance = 0.8660254 / math.sin(math.radians(fov_deg / 2))
    e = math.radians(elevation_deg)
    cams = []
    for k in range(frames):
        a = 2 * math.pi * k / frames
        d = np.array([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)])
        cams.append(Camera(tuple(distance * d), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                           math.radians(fov_deg), size, size))
    return cams


def lit_renders(mesh: Mesh, cameras: list[Camera], albedo: np.ndarray,
                material: np.ndarray | None = None) -> list[np.ndarray]:
    """(H, W, 3) uint8 lit renders of the textured mesh, one per camera, in one GL context."""
    with LitRenderer(mesh, albedo, material) as renderer:
        return [renderer.render(c)[0] for c in cameras]


def turntable(mesh: Mesh, albedo: np.ndarray, material: np.ndarray | None = None,
              frames: int = 24, size: int = 256) -> list[np.ndarray]:
    """Lit renders from `frames` azimuths around +Y, as (size, size, 3) uint8 frames."""
    return lit_renders(mesh, orbit_cameras(frames, size), albedo, material)


def gltf_metallic_roughness(packed: np.ndarray) -> np.ndarray:
    """(T, T, 3) packed (metallic, roughness, 0), as `complete` and `fill` write it, in glTF's
    metallicRoughnessTexture layout (0, roughness, metallic)."""
    return np.stack([np.zeros_like(packed[..., 0]), packed[..., 1], packed[..., 0]], axis=-1)


def turntable_pair(mesh: Mesh, before: tuple[np.ndarray, np.ndarray | None],
                   after: tuple[np.ndarray, np.ndarray | None], frames: int = 24,
                   size: int = 256) -> list[np.ndarray]:
    """`turntable` of two (albedo, material) textures side by side, turning together:
    (size, 2 size, 3) uint8 frames, before on the left."""
    left = turntable(mesh, *before, frames=frames, size=size)
    right = turntable(mesh, *after, frames=frames, size=size)
    return [np.concatenate([a, b], axis=1) for a, b in zip(left, right, strict=True)]


def _towards(direction: np.ndarray) -> np.ndarray:
    """(4, 4) pose of a directional light shining along `direction` (pyrender lights shine
    down their local -Z)."""
    z = -np.asarray(direction, dtype=np.float64)
    z /= np.linalg.norm(z)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return pose
