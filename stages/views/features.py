"""Per-vertex surface features of a mesh that procedural textures follow: convexity at two scales,
ambient occlusion, up-facing orientation and height.

All features are computed on the mesh welded by exact position, so seam-split copies of a vertex
(same position, different UV) get identical values. Lengths are in the working frame (unit cube).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse
import trimesh

from stages.geometry.mesh import Mesh

# Column order of `SurfaceFeatures.as_matrix()`, the `features` argument of `albedo_at`.
FEATURE_NAMES = ("convexity_fine", "convexity_coarse", "occlusion", "up_facing", "height")
CONDITIONING_SEED = 0  # the occlusion rays of `conditioning_features`


@dataclass(frozen=True)
class SurfaceFeatures:
    """Per-vertex features, one row per mesh vertex (seam copies included).

    convexity : (V, 2) float32, (-1, 1): displacement of the vertex from its smoothed position
                along the normal at a fine and a coarse scale, relative to the mesh's median
                and robustly normalised per mesh (tanh of displacement over its 90th percentile
                magnitude, floored so a sphere stays near 0); > 0 on bumps and ridges, < 0 in
                creases and pits (relative to the mesh's typical curvature, so a closed mesh is
                not convex everywhere)
    occlusion : (V,) float32, [0, 1]: cosine-weighted fraction of the hemisphere above the vertex
                blocked within the occlusion distance (0 open, 1 fully enclosed)
    up_facing : (V,) float32, [0, 1]: (n_y + 1) / 2 of the vertex normal (1 faces +Y)
    height    : (V,) float32, [0, 1]: y rescaled over the mesh's bounding box (0 bottom, 1 top)
    """

    convexity: np.ndarray
    occlusion: np.ndarray
    up_facing: np.ndarray
    height: np.ndarray

    def as_matrix(self) -> np.ndarray:
        """(V, 5) float32 features in `FEATURE_NAMES` order."""
        return np.column_stack(
            [self.convexity, self.occlusion, self.up_facing, self.height]
        ).astype(np.float32)


def surface_features(
    mesh: Mesh,
    rng: np.random.Generator,
    *,
    convexity_radii: tuple[float, float] = (0.015, 0.06),
    n_directions: int = 32,
    occlusion_distance: float = 0.25,
) -> SurfaceFeatures:
    """Compute the per-vertex features of `mesh`.

    mesh               : working-frame mesh (unit cube, +Y up)
    rng                : draws the `n_directions` occlusion ray directions (shared by all vertices)
    convexity_radii    : (fine, coarse) smoothing radii in working-frame units; the smoothing is
                         `round((radius / mean_edge)^2)` steps of uniform neighbour averaging
    n_directions       : rays per vertex for occlusion (each flipped into the normal's hemisphere)
    occlusion_distance : hits farther than this (working-frame units) do not occlude
    returns SurfaceFeatures with one row per vertex of `mesh`
    """
    if len(mesh.faces) == 0:
        raise ValueError("mesh has no faces: surface features need a triangle mesh")
    if n_directions < 1:
        raise ValueError(f"n_directions must be >= 1, got {n_directions}")
    if occlusion_distance <= 0:
        raise ValueError(f"occlusion_distance must be > 0, got {occlusion_distance}")

    # Weld seam copies by exact position; every feature is computed per welded vertex.
    positions, weld = np.unique(mesh.vertices, axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    faces = weld[mesh.faces]
    first = np.zeros(len(positions), dtype=np.int64)
    first[weld[::-1]] = np.arange(len(weld))[::-1]
    normals = mesh.vertex_normals[first]  # already identical across seam copies

    edges = np.unique(np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    edges = edges[edges[:, 0] != edges[:, 1]]
    mean_edge = float(
        np.linalg.norm(positions[edges[:, 0]] - positions[edges[:, 1]], axis=1).mean()
    )

    averaging = _neighbour_averaging(edges, len(positions))
    convexity = np.column_stack(
        [
            _convexity(
                positions, normals, averaging, max(1, round((r / mean_edge) ** 2)), mean_edge
            )
            for r in convexity_radii
        ]
    )
    occlusion = _occlusion(
        positions, faces, normals, rng, n_directions, occlusion_distance, 0.1 * mean_edge
    )
    y = positions[:, 1]
    extent = y.max() - y.min()
    height = (y - y.min()) / extent if extent > 0 else np.full_like(y, 0.5)
    return SurfaceFeatures(
        convexity=convexity[weld].astype(np.float32),
        occlusion=occlusion[weld].astype(np.float32),
        up_facing=((normals[:, 1] + 1.0) / 2.0)[weld].astype(np.float32),
        height=height[weld].astype(np.float32),
    )


def conditioning_features(mesh: Mesh) -> np.ndarray:
    """(V, 5) float32 surface features of `mesh` as the model is conditioned on them
    (`PatchBatch.features`): `FEATURE_NAMES` order, each in [-1, 1] (convexity as it is, the
    others 2 x - 1). The occlusion rays come from a fixed generator, so training patches,
    brushes and completion targets of one mesh see the same values."""
    return centre(surface_features(mesh, np.random.default_rng(CONDITIONING_SEED)).as_matrix())


def centre(features: np.ndarray) -> np.ndarray:
    """(N, 5) float features in `FEATURE_NAMES` order mapped to [-1, 1]: convexity as it is,
    the others (in [0, 1]) 2 x - 1; the same dtype."""
    f = np.asarray(features)
    return np.column_stack([f[:, :2], 2 * f[:, 2:] - 1])


def _neighbour_averaging(edges: np.ndarray, n: int) -> scipy.sparse.csr_matrix:
    """(n, n) row-stochastic matrix averaging each vertex's 1-ring (isolated vertices keep
    themselves)."""
    i = np.concatenate([edges[:, 0], edges[:, 1]])
    j = np.concatenate([edges[:, 1], edges[:, 0]])
    adjacency = scipy.sparse.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    degree = np.asarray(adjacency.sum(axis=1)).reshape(-1)
    isolated = np.flatnonzero(degree == 0)
    adjacency = adjacency + scipy.sparse.csr_matrix(
        (np.ones(len(isolated)), (isolated, isolated)), shape=(n, n)
    )
    degree[isolated] = 1.0
    return scipy.sparse.diags(1.0 / degree) @ adjacency


def _convexity(
    positions: np.ndarray,
    normals: np.ndarray,
    averaging: scipy.sparse.csr_matrix,
    steps: int,
    mean_edge: float,
) -> np.ndarray:
    """(n,) normal displacement of each vertex from its `steps`-times smoothed position, minus its
    median over the mesh, tanh-normalised by its 90th percentile magnitude, or by the displacement
    a sphere of radius 1 would have (steps * mean_edge^2 / 2) when that is larger, so a
    featureless surface stays near 0 instead of having its tessellation noise blown up."""
    smoothed = positions
    for _ in range(steps):
        smoothed = averaging @ smoothed
    displacement = np.einsum("ij,ij->i", positions - smoothed, normals)
    relative = displacement - np.median(displacement)
    scale = max(np.quantile(np.abs(relative), 0.9), 0.5 * steps * mean_edge**2)
    return np.tanh(relative / scale)


def _occlusion(
    positions: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    rng: np.random.Generator,
    n_directions: int,
    max_distance: float,
    offset: float,
) -> np.ndarray:
    """(n,) cosine-weighted blocked fraction of each vertex's hemisphere, by Embree ray casting."""
    directions = rng.standard_normal((n_directions, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    cosine = normals @ directions.T  # (n, d)
    ray_dirs = directions[None, :, :] * np.where(cosine < 0, -1.0, 1.0)[:, :, None]
    weight = np.abs(cosine)
    origins = np.repeat(positions + offset * normals, n_directions, axis=0)

    caster = trimesh.ray.ray_pyembree.RayMeshIntersector(
        trimesh.Trimesh(vertices=positions, faces=faces, process=False)
    )
    _, ray_index, hits = caster.intersects_id(
        origins, ray_dirs.reshape(-1, 3), multiple_hits=False, return_locations=True
    )
    blocked = np.zeros(len(origins), dtype=bool)
    near = np.linalg.norm(hits - origins[ray_index], axis=1) <= max_distance
    blocked[ray_index[near]] = True
    total = weight.sum(axis=1)
    blocked_weight = (weight * blocked.reshape(weight.shape)).sum(axis=1)
    return np.divide(blocked_weight, total, out=np.zeros_like(total), where=total > 0)
