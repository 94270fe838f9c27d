"""Reference brushes (paper 4.1): libraries of reference patches for one particular texture.

A `Brush` holds N square patches, each with its colour (albedo, and optionally packed PBR
material), known-mask, coverage, camera-frame normals and relative positions, plus one full
reference image for the model's global embedding. Three sources, one sampler (local cameras as in
training, `stages.geometry.sampling.sample_local_cameras`, rendered by
`stages.geometry.patches.render_patches`):
- `brush_from_view`: a single view of the mesh, back-projected into a partial texture; cameras
  are sampled by the view's face weights (automatic mode) or on the faces the user selected
  (user-guided mode), and patches that are not mostly known are rejected;
- `brush_from_material`: a PBR material (albedo, normal, optionally roughness and metallic maps)
  tiled over a flat square, the normal map applied through tangent-space normal mapping;
- `brush_from_mesh`: the complete texture of another mesh.

When no candidate patch is covered and known enough, the sampler relaxes before it fails: lower
`min_known` levels, then closer cameras (`PatchSampling.relax_known`, `.relax_distance`); the
brush's `info` says which setting was used and what was tried.

Material channels are packed as RGB = (metallic, roughness, 0) (paper 4.3) and completed by the
same model as albedo.

The brush artifact is a folder (this module's only file I/O, with `read_material_folder`):
    patches.npz  arrays albedo, known, coverage, normals, positions, reference, features
                 (+ material), uncompressed, fixed member order and timestamps (same brush,
                 same bytes)
    brush.json   {"format": "gloss.brush", "version": 1, "source", "count", "resolution",
                  "has_material", "info"}
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.patches import KNOWN_THRESHOLD, Patches, render_patches
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.sampling import sample_global_cameras, sample_local_cameras
from stages.geometry.texture import render_material
from stages.views.features import conditioning_features

FORMAT = "gloss.brush"
VERSION = 1
SOURCES = ("view", "material", "mesh")
REFERENCE_SIZE = 64  # side of the stored reference image
_ARRAYS = ("albedo", "known", "coverage", "normals", "positions")


@dataclass(frozen=True)
class PatchSampling:
    """How brush patches are sampled (the paper's local cameras)."""

    count: int = 64  # patches in the brush
    resolution: int = 64  # patch side in pixels; must match the targets' patch size
    distance: float = 0.25  # camera distance from the surface, unit-cube units (paper: 0.25)
    fov_range: tuple[float, float] = (0.4, 0.8)  # vertical field of view, radians (paper)
    min_known: float = 0.9  # view brushes: least known fraction of a patch's covered pixels
    min_coverage: float = 0.5  # least fraction of a patch's pixels on the mesh (never relaxed)
    oversample: int = 4  # candidate cameras drawn per wanted patch before rejection
    # When no candidate passes: the min_known levels (those below min_known) tried next on the
    # same candidates, then the distance factors tried, each with min_known and these levels.
    relax_known: tuple[float, ...] = (0.75, 0.5)
    relax_distance: tuple[float, ...] = (0.7, 0.5)

    def __post_init__(self) -> None:
        if self.count < 1 or self.resolution < 1 or self.oversample < 1:
            raise ValueError(
                f"count, resolution and oversample must be >= 1, got {self.count}, "
                f"{self.resolution}, {self.oversample}"
            )
        if not (0.0 <= self.min_known <= 1.0 and 0.0 <= self.min_coverage <= 1.0):
            raise ValueError(
                f"min_known and min_coverage are fractions in [0, 1], got {self.min_known}, "
                f"{self.min_coverage}"
            )
        if not all(0.0 <= k <= 1.0 for k in self.relax_known) or not all(
            0.0 < f <= 1.0 for f in self.relax_distance
        ):
            raise ValueError(
                f"relax_known are fractions in [0, 1] and relax_distance factors in (0, 1], got "
                f"{self.relax_known}, {self.relax_distance}"
            )


@dataclass(frozen=True, eq=False)
class Brush:
    """A library of N reference patches of side H = W (numpy float32, zero off the mesh).

    albedo    : (N, H, W, 3) linear albedo
    known     : (N, H, W) {0, 1}, albedo (and material) known there
    coverage  : (N, H, W) {0, 1}, pixel on the surface
    normals   : (N, H, W, 3) camera-frame unit normals
    positions : (N, H, W, 3) positions relative to the anchor pixel, camera frame
    reference : (h, w, 3) linear full reference image for the global embedding
    material  : (N, H, W, 3) packed (metallic, roughness, 0), or None
    features  : (N, H, W, 5) surface features of the source mesh (`conditioning_features`), or
                None (a brush written before they were stored)
    source    : "view", "material" or "mesh"
    info      : JSON-ready notes on how the brush was made
    """

    albedo: np.ndarray
    known: np.ndarray
    coverage: np.ndarray
    normals: np.ndarray
    positions: np.ndarray
    reference: np.ndarray
    material: np.ndarray | None = None
    features: np.ndarray | None = None
    source: str = "view"
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        arrays = {name: np.asarray(getattr(self, name), dtype=np.float32) for name in _ARRAYS}
        albedo = arrays["albedo"]
        if albedo.ndim != 4 or albedo.shape[3] != 3 or albedo.shape[1] != albedo.shape[2]:
            raise ValueError(f"brush albedo must be (N, H, H, 3), got {albedo.shape}")
        n, h = albedo.shape[:2]
        if n == 0:
            raise ValueError("a brush needs at least one patch, got none")
        expected = {"known": (n, h, h), "coverage": (n, h, h), "normals": (n, h, h, 3)}
        expected["positions"] = (n, h, h, 3)
        for name, shape in expected.items():
            if arrays[name].shape != shape:
                raise ValueError(f"brush {name} must be {shape}, got {arrays[name].shape}")
        if self.material is not None:
            material = np.asarray(self.material, dtype=np.float32)
            if material.shape != (n, h, h, 3):
                raise ValueError(
                    f"brush material must be (N, H, H, 3) = {(n, h, h, 3)}, got {material.shape}"
                )
            object.__setattr__(self, "material", material)
        if self.features is not None:
            features = np.asarray(self.features, dtype=np.float32)
            if features.ndim != 4 or features.shape[:3] != (n, h, h):
                raise ValueError(
                    f"brush features must be (N, H, H, F) = {(n, h, h)} + (F,), got "
                    f"{features.shape}"
                )
            object.__setattr__(self, "features", features)
        reference = np.asarray(self.reference, dtype=np.float32)
        if reference.ndim != 3 or reference.shape[2] != 3:
            raise ValueError(f"brush reference must be (h, w, 3), got {reference.shape}")
        if self.source not in SOURCES:
            raise ValueError(f"brush source must be one of {SOURCES}, got {self.source!r}")
        for name, value in arrays.items():
            object.__setattr__(self, name, value)
        object.__setattr__(self, "reference", reference)

    @property
    def count(self) -> int:
        """N, the number of patches."""
        return self.albedo.shape[0]

    @property
    def resolution(self) -> int:
        """H = W, the patch side in pixels."""
        return self.albedo.shape[1]

    def patches(self, indices: Sequence[int] | np.ndarray) -> Patches:
        """The chosen patches as `Patches` (library patches carry no gbuffers or cameras)."""
        idx = np.asarray(indices, dtype=np.int64)
        return Patches(
            albedo=self.albedo[idx],
            known=self.known[idx],
            coverage=self.coverage[idx],
            normals=self.normals[idx],
            positions=self.positions[idx],
            material=None if self.material is None else self.material[idx],
            gbuffers=[],
            cameras=[],
            features=None if self.features is None else self.features[idx],
        )


class MaterialMaps(NamedTuple):
    """A PBR material's maps (any sizes; each tiles the unit UV square).

    albedo    : (H, W, 3) float32 linear base colour
    normal    : (H', W', 3) float32 tangent-space normals in [-1, 1] (+Y up in the image, the
                OpenGL convention), or None for a flat material
    roughness : (H'', W'') float32 in [0, 1], or None
    metallic  : (H''', W''') float32 in [0, 1], or None
    """

    albedo: np.ndarray
    normal: np.ndarray | None = None
    roughness: np.ndarray | None = None
    metallic: np.ndarray | None = None


# -- the three sources ---------------------------------------------------------------------


def brush_from_view(
    mesh: Mesh,
    caster: RayCaster,
    texture: np.ndarray,
    alpha: np.ndarray,
    face_weights: np.ndarray,
    reference: np.ndarray,
    rng: np.random.Generator,
    sampling: PatchSampling = PatchSampling(),
    faces: Sequence[int] | np.ndarray | None = None,
) -> Brush:
    """A brush from one view of the mesh, back-projected into a partial texture.

    texture      : (T, T, 3) float linear partial albedo texture (`backproject` of the view)
    alpha        : (T, T) float {0, 1}, texels the view reached
    face_weights : (F,) float >= 0, the view's face sampling weights (`face_sampling_weights`)
    reference    : (h, w, 3) float linear, the view's albedo image (the global embedding)
    faces        : optional face indices: user-guided mode, cameras only on these faces
    """
    weights = np.asarray(face_weights, dtype=np.float64)
    if weights.shape != (len(mesh.faces),):
        raise ValueError(
            f"face_weights must be (F,) = ({len(mesh.faces)},), got {weights.shape}: pass the "
            "view's face_weights.npy"
        )
    if faces is not None:
        weights, chosen = _only_faces(weights, faces)
        if weights.sum() <= 0:
            raise ValueError(
                f"none of the {len(chosen)} selected faces is seen by the view (their face "
                "weights are all 0): select faces inside the view's known region"
            )
    elif not weights.sum() > 0:
        raise ValueError("face_weights are all 0: the view sees no face; pick another view")
    return _sample_brush(
        mesh,
        caster,
        weights,
        rng,
        sampling,
        "view",
        reference,
        texture,
        alpha,
        None,
        min_known=sampling.min_known,
        info={"faces": None if faces is None else len(chosen)},
    )


def brush_from_material(
    maps: MaterialMaps,
    rng: np.random.Generator,
    sampling: PatchSampling = PatchSampling(),
    tiles_per_unit: float = 4.0,
) -> Brush:
    """A brush from a PBR material tiled over a flat square (side 2, facing +Z).

    maps           : the material's maps
    tiles_per_unit : material repeats per unit-cube unit (sets the texel scale of the patches)
    Cameras look at the square's centre region only, so every patch lies fully on it. The brush
    has a material channel when the material has a roughness or a metallic map.
    """
    albedo = _check_map(maps.albedo, "albedo", 3)
    normal = None if maps.normal is None else _check_map(maps.normal, "normal", 3)
    material = None
    if maps.roughness is not None or maps.metallic is not None:
        material = pack_material(maps.metallic, maps.roughness)
    if not tiles_per_unit > 0:
        raise ValueError(f"tiles_per_unit must be > 0, got {tiles_per_unit}")
    square = flat_square(tiles_per_unit, normal)
    caster = RayCaster(square)
    # centre region: a camera's footprint (< 0.35 across) stays on the square
    centres = square.triangles.mean(axis=1)
    weights = np.where(np.abs(centres[:, :2]).max(axis=1) < 0.6, square.face_areas, 0.0)
    reference = cv2.resize(albedo, (REFERENCE_SIZE, REFERENCE_SIZE), interpolation=cv2.INTER_AREA)
    return _sample_brush(
        square,
        caster,
        weights,
        rng,
        sampling,
        "material",
        reference,
        albedo,
        None,
        material,
        min_known=0.0,
        info={"tiles_per_unit": tiles_per_unit},
    )


def brush_from_mesh(
    mesh: Mesh,
    texture: np.ndarray | None,
    rng: np.random.Generator,
    sampling: PatchSampling = PatchSampling(),
    material: np.ndarray | None = None,
    faces: Sequence[int] | np.ndarray | None = None,
) -> Brush:
    """A brush from the texture of another (or the same) mesh, or from a region of it.

    mesh     : that mesh (working frame)
    texture  : (T, T, 3) float linear albedo texture of `mesh`; None is an error (a mesh
               without a texture has nothing to sample)
    material : optional (T', T', 3) packed material texture of `mesh`
    faces    : optional face indices: cameras only on these faces (a region of the texture)
    The reference image is a render of the textured mesh from one global camera.
    """
    if texture is None:
        raise ValueError(
            "the mesh has no texture to make a brush from: give it a texture (e.g. the "
            "complete.texture of that mesh) or pick a textured mesh"
        )
    caster = RayCaster(mesh)
    has_uv_area = np.abs(mesh.uv_face_areas) > 0
    weights = np.where(has_uv_area, mesh.face_areas, 0.0)
    chosen = None
    if faces is not None:
        weights, chosen = _only_faces(weights, faces)
    if not weights.sum() > 0:
        raise ValueError("the mesh has no face with UV area: it cannot carry a texture"
                         if faces is None else "none of the selected faces has UV area: "
                         "select faces the texture covers")
    camera = sample_global_cameras(1, rng, resolution=2 * REFERENCE_SIZE)[0]
    view = render_material(render_gbuffer(mesh, camera, caster), texture).albedo
    reference = cv2.resize(view, (REFERENCE_SIZE, REFERENCE_SIZE), interpolation=cv2.INTER_AREA)
    return _sample_brush(
        mesh,
        caster,
        weights,
        rng,
        sampling,
        "mesh",
        reference,
        texture,
        None,
        material,
        min_known=0.0,
        info={} if chosen is None else {"faces": len(chosen)},
    )


def _only_faces(weights: np.ndarray, faces: Sequence[int] | np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """The (F,) face weights zeroed outside `faces`, and the faces (`check_faces` against F)."""
    chosen = check_faces(faces, len(weights))
    keep = np.zeros(len(weights), dtype=bool)
    keep[chosen] = True
    return np.where(keep, weights, 0.0), chosen


def view_reference(
    mesh: Mesh, caster: RayCaster, camera: Camera, texture: np.ndarray, alpha: np.ndarray
) -> np.ndarray:
    """The global reference image of a view brush: the partial texture rendered through the
    view's camera (the view's known albedo, black elsewhere), (64, 64, 3) float32 linear."""
    images = render_material(render_gbuffer(mesh, camera, caster), texture, alpha)
    view = images.albedo * (images.alpha >= KNOWN_THRESHOLD)[..., None]
    return cv2.resize(view, (REFERENCE_SIZE, REFERENCE_SIZE), interpolation=cv2.INTER_AREA)


def pack_material(metallic: np.ndarray | None, roughness: np.ndarray | None) -> np.ndarray:
    """RGB = (metallic, roughness, 0): the PBR channels as the model's 3-channel image.

    metallic, roughness : (H, W) float in [0, 1] (either may be None: metallic 0, roughness
                          0.5); given both, they must have one size
    returns (H, W, 3) float32
    """
    maps = [m for m in (metallic, roughness) if m is not None]
    if not maps:
        raise ValueError("pack_material needs a metallic or a roughness map, got neither")
    shapes = {np.shape(m) for m in maps}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(
            f"metallic and roughness must be (H, W) maps of one size, got {sorted(shapes)}: "
            "resize one to the other"
        )
    shape = next(iter(shapes))
    met = np.zeros(shape, np.float32) if metallic is None else np.asarray(metallic, np.float32)
    rough = np.full(shape, 0.5, np.float32) if roughness is None else np.asarray(roughness)
    return np.stack([met, rough.astype(np.float32), np.zeros(shape, np.float32)], axis=2)


def flat_square(tiles_per_unit: float, normal_map: np.ndarray | None, n: int = 16) -> Mesh:
    """Square of side 2 in the z = 0 plane facing +Z, centred at the origin, n x n cells, uv =
    (x, y) * tiles_per_unit (the texture repeats), tangent +u along +X."""
    s = np.linspace(-1.0, 1.0, n + 1)
    x, y = np.meshgrid(s, s, indexing="xy")
    vertices = np.stack([x, y, np.zeros_like(x)], axis=-1).reshape(-1, 3)
    uv = vertices[:, :2] * tiles_per_unit
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    return Mesh(vertices, faces, uv, normal_map=normal_map)


def check_faces(faces: Sequence[int] | np.ndarray, n_faces: int) -> np.ndarray:
    """Selected face indices as a sorted unique (n,) int64 array, checked against 0..n_faces-1."""
    f = np.asarray(faces)
    if f.ndim != 1 or f.size == 0 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(
            f"faces must be a non-empty list of integer face indices, got shape {f.shape} "
            f"dtype {f.dtype}"
        )
    bad = f[(f < 0) | (f >= n_faces)]
    if bad.size:
        raise ValueError(
            f"faces out of range: {bad[:5].tolist()} (the mesh has faces 0..{n_faces - 1}): "
            "index faces of the prepared (working) mesh"
        )
    return np.unique(f.astype(np.int64))


# -- the brush artifact ----------------------------------------------------------------------


def save_brush(folder: str | os.PathLike, brush: Brush) -> None:
    """Write `brush` into `folder` (created if missing): patches.npz and brush.json."""
    from stages.io.artifacts import write_json, write_npz

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    arrays = {name: getattr(brush, name) for name in (*_ARRAYS, "reference")}
    for name in ("material", "features"):
        if getattr(brush, name) is not None:
            arrays[name] = getattr(brush, name)
    write_npz(folder / "patches.npz", arrays)
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "source": brush.source,
        "count": brush.count,
        "resolution": brush.resolution,
        "has_material": brush.material is not None,
        "info": brush.info,
    }
    write_json(folder / "brush.json", meta)


def load_brush(folder: str | os.PathLike) -> Brush:
    """Read a brush folder written by `save_brush`."""
    from stages.io.artifacts import read_npz, read_versioned_json
    folder = Path(folder)
    meta = read_versioned_json(folder / "brush.json", FORMAT, VERSION, "brush", "make_brush")
    arrays = read_npz(folder / "patches.npz")
    return Brush(
        **{name: arrays[name] for name in (*_ARRAYS, "reference")},
        material=arrays.get("material"),
        features=arrays.get("features"),
        source=meta["source"],
        info=meta["info"],
    )


# File-name words of each map in a material folder (matched against the words of a file's stem,
# e.g. "bricks_BaseColor.png" or "Rock051_1K_NormalGL.jpg").
_MAP_WORDS = {
    "albedo": {"albedo", "basecolor", "diffuse", "color", "colour"},
    "normal": {"normal", "normalgl", "normaldx", "nor"},
    "roughness": {"roughness", "rough"},
    "metallic": {"metallic", "metalness", "metal"},
}
_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff"}


def read_material_folder(folder: str | os.PathLike) -> MaterialMaps:
    """Read a PBR material folder: one image per map, recognised by a word of its file name
    (albedo / basecolor / diffuse / color; normal / normalgl / normaldx; roughness; metallic /
    metalness), words all files share excepted. Albedo is required. Colour is sRGB-decoded;
    normal, roughness and metallic are data (a DirectX "normaldx" map has its green channel
    flipped to OpenGL's +Y up)."""
    from stages.io.images import read_image

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"material folder {folder} does not exist")
    images = [p for p in sorted(folder.iterdir()) if p.suffix.lower() in _IMAGE_SUFFIXES]
    words = {p: set(re.split(r"[^a-z0-9]+", p.stem.lower())) for p in images}
    # words every file shares name the material, not a map ("metal_basecolor", "metal_metallic")
    shared = set.intersection(*words.values()) if len(images) > 1 else set()
    found: dict[str, list[Path]] = {kind: [] for kind in _MAP_WORDS}
    for path in images:
        for kind, names in _MAP_WORDS.items():
            if (words[path] - shared) & names:
                found[kind].append(path)
    for kind, paths in found.items():
        if len(paths) > 1:
            raise ValueError(
                f"material folder {folder} has {len(paths)} {kind} maps "
                f"({', '.join(p.name for p in paths)}): keep one"
            )
    if not found["albedo"]:
        raise FileNotFoundError(
            f"material folder {folder} has no albedo map (files: "
            f"{', '.join(sorted(p.name for p in folder.iterdir())) or 'none'}): add e.g. "
            "albedo.png or basecolor.png"
        )
    albedo = read_image(found["albedo"][0])[..., :3]
    normal = None
    if found["normal"]:
        path = found["normal"][0]
        normal = read_image(path, srgb=False)[..., :3] * 2.0 - 1.0
        if "normaldx" in path.stem.lower():
            normal[..., 1] *= -1.0

    def scalar(kind: str) -> np.ndarray | None:
        return read_image(found[kind][0], srgb=False)[..., 0] if found[kind] else None

    return MaterialMaps(albedo, normal, scalar("roughness"), scalar("metallic"))


# -- private helpers -------------------------------------------------------------------------


def _sample_brush(
    mesh: Mesh,
    caster: RayCaster,
    weights: np.ndarray,
    rng: np.random.Generator,
    sampling: PatchSampling,
    source: str,
    reference: np.ndarray,
    texture: np.ndarray,
    alpha: np.ndarray | None,
    material: np.ndarray | None,
    min_known: float,
    info: dict[str, Any],
) -> Brush:
    """Draw candidate local cameras by `weights`, render them, keep the first `count` patches
    that are covered and known enough.

    When no candidate passes, the thresholds relax before giving up: first min_known steps
    down through `sampling.relax_known` on the same candidates, then cameras are drawn closer
    (`sampling.relax_distance` x distance; a smaller footprint fits a fragmented known region)
    and tried with min_known and each lower level again. The first setting that passes any
    patch is kept; `info` records it ("min_known", "distance") and every setting tried
    ("attempts": min_known, distance and how many of the candidates rendered passed). Only when
    all fail is it an error."""
    tex = _check_map(texture, "texture", 3)
    if alpha is not None:
        alpha = np.asarray(alpha, dtype=np.float32)
        if alpha.shape != tex.shape[:2]:
            raise ValueError(f"alpha must be {tex.shape[:2]} like the texture, got {alpha.shape}")
    wanted = sampling.count * sampling.oversample
    levels = [min_known, *sorted((k for k in sampling.relax_known if k < min_known), reverse=True)]
    features = conditioning_features(mesh)
    attempts: list[dict[str, Any]] = []
    for factor in (1.0, *sampling.relax_distance):
        # 1. Candidates at this distance, rendered until `count` pass the asked thresholds.
        distance = sampling.distance * factor
        cameras = sample_local_cameras(
            mesh,
            weights,
            wanted,
            rng,
            distance_range=(distance, distance),
            fov_range=sampling.fov_range,
            resolution=sampling.resolution,
        ).cameras
        patches, covered, known = _render_candidates(
            mesh, caster, cameras, tex, alpha, material, features, sampling, min_known
        )
        # 2. The first min_known level any candidate passes (relaxed levels re-render them).
        for level in levels:
            good = np.flatnonzero((covered >= sampling.min_coverage) & (known >= level))
            attempts.append({"min_known": level, "distance": distance, "passed": len(good)})
            if len(good) == 0:
                continue
            if level != min_known:
                chosen = [cameras[i] for i in good[: sampling.count]]
                patches, _, _ = _render_candidates(
                    mesh, caster, chosen, tex, alpha, material, features, sampling, level
                )
            return _brush_of(
                patches,
                sampling,
                source,
                reference,
                {**info, "candidates": wanted, "min_known": level, "distance": distance,
                 "min_coverage": sampling.min_coverage, "attempts": attempts},
            )
    known_tried = ", ".join(f"{k:.0%}" for k in levels)
    distances = ", ".join(f"{sampling.distance * f:.3g}" for f in (1.0, *sampling.relax_distance))
    raise ValueError(
        f"no sampled patch is {sampling.min_coverage:.0%} covered and known enough: tried "
        f"min_known {known_tried} at distances {distances} ({wanted} candidates each); the "
        f"known region is too small or too fragmented for {sampling.resolution} px patches: use "
        "a view that sees more of the surface (a view coarser than the texture dots its known "
        "region: keep backproject's close_holes on), smaller patches, or select faces inside "
        "the known region"
    )


def _render_candidates(
    mesh: Mesh,
    caster: RayCaster,
    cameras: Sequence[Camera],
    tex: np.ndarray,
    alpha: np.ndarray | None,
    material: np.ndarray | None,
    features: np.ndarray,
    sampling: PatchSampling,
    min_known: float,
) -> tuple[list[tuple[Patches, np.ndarray]], np.ndarray, np.ndarray]:
    """Render `cameras` in chunks of `count`, stopping once `count` patches pass min_coverage
    and `min_known`. Returns the passing patches per chunk as (patches, indices in the chunk),
    and the coverage and known fractions of every candidate rendered (a prefix of `cameras`)."""
    patches, covered, known = [], [], []
    kept = 0
    for start in range(0, len(cameras), sampling.count):
        chunk = cameras[start : start + sampling.count]
        p = render_patches(mesh, caster, chunk, tex, alpha, material, features)
        covered.append(p.coverage.mean(axis=(1, 2)))
        known.append(p.known.sum(axis=(1, 2)) / np.maximum(p.coverage.sum(axis=(1, 2)), 1.0))
        good = np.flatnonzero((covered[-1] >= sampling.min_coverage) & (known[-1] >= min_known))
        patches.append((p, good))
        kept += len(good)
        if kept >= sampling.count:
            break
    return patches, np.concatenate(covered), np.concatenate(known)


def _brush_of(
    patches: list[tuple[Patches, np.ndarray]],
    sampling: PatchSampling,
    source: str,
    reference: np.ndarray,
    info: dict[str, Any],
) -> Brush:
    """The first `count` passing patches as a brush; `info` gains the sampling's notes."""
    take = {name: [] for name in ("albedo", "known", "coverage", "normals", "positions",
                                  "features")}
    mats = []
    for p, good in patches:
        for name in take:
            take[name].append(getattr(p, name)[good])
        if p.material is not None:
            mats.append(p.material[good])
    arrays = {name: np.concatenate(v)[: sampling.count] for name, v in take.items()}
    return Brush(
        **arrays,
        reference=reference,
        material=np.concatenate(mats)[: sampling.count] if mats else None,
        source=source,
        info={
            **info,
            "resolution": sampling.resolution,
            "fov_range": list(sampling.fov_range),
            "mean_known": float(arrays["known"].sum() / max(arrays["coverage"].sum(), 1.0)),
        },
    )


def _check_map(image: np.ndarray, name: str, channels: int) -> np.ndarray:
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != channels or 0 in img.shape:
        raise ValueError(f"{name} must be (H, W, {channels}), got {img.shape}")
    return img
