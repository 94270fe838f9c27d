"""UV unwrapping with xatlas, isolated in a child process.

xatlas is C++ and can crash (segfault) or run for a very long time on unusual meshes. It therefore
runs in a `spawn`ed child process with a time limit; a crash, a timeout, a non-zero exit or an
exception in the child becomes an `UnwrapError` naming the mesh and what to try, and the calling
process carries on.

Only meshes without UVs are unwrapped (see `stages.geometry.prepare`): a mesh's own UVs are kept.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import signal
import traceback
from collections.abc import Callable
from typing import NamedTuple

import numpy as np


class UnwrapError(RuntimeError):
    """xatlas failed, crashed or ran out of time on a mesh."""


class UVAtlas(NamedTuple):
    """A new UV layout and the vertex splitting it needs.

    vertex_map : (V', ) int64, the input vertex each output vertex copies (seams split vertices)
    faces      : (F, 3) int64 indices into the output vertices, same face order as the input
    uv         : (V', 2) float64 in [0, 1], OBJ convention (v = 0 at the bottom image row)
    charts     : number of UV charts
    """

    vertex_map: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    charts: int


AtlasFunction = Callable[[np.ndarray, np.ndarray, int, int], UVAtlas]


def xatlas_atlas(vertices: np.ndarray, faces: np.ndarray, resolution: int, padding: int) -> UVAtlas:
    """Chart, parametrise and pack with xatlas (runs inside the child process).

    vertices : (V, 3) float, any frame; faces : (F, 3) int. Every chart comes out counter-
    clockwise (positive UV area): xatlas mirrors some charts (in packing rotations and in
    parametrisation), and mirrored charts break tangent-space normal maps. So packing does not
    rotate charts freely, and any chart still mirrored is flipped (u -> -u) and the atlas packed
    again.
    """
    import xatlas

    pack = xatlas.PackOptions()
    pack.resolution = resolution
    pack.padding = padding
    pack.rotate_charts = False
    pack.rotate_charts_to_axis = True
    atlas = xatlas.Atlas()
    atlas.add_mesh(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32))
    atlas.generate(xatlas.ChartOptions(), pack)
    vertex_map, new_faces, uv = (np.asarray(a) for a in atlas[0])
    signed = _signed_areas(uv.astype(np.float64), new_faces.astype(np.int64))
    flipped = np.zeros(len(uv), dtype=bool)
    for i in range(atlas.get_mesh_chart_count(0)):
        chart_faces = np.asarray(atlas.get_mesh_chart(0, i).faces)
        if signed[chart_faces].sum() < 0:
            flipped[new_faces[chart_faces].reshape(-1)] = True
    if flipped.any():
        uv = uv.copy()
        uv[flipped, 0] = -uv[flipped, 0]
        repack = xatlas.Atlas()
        repack.add_uv_mesh(np.asarray(uv, np.float32), np.asarray(new_faces, np.uint32))
        repack.generate(xatlas.ChartOptions(), pack)
        repacked_map, new_faces, uv = (np.asarray(a) for a in repack[0])
        vertex_map = vertex_map[repacked_map]
    return UVAtlas(
        vertex_map.astype(np.int64),
        new_faces.astype(np.int64),
        uv.astype(np.float64),
        int(atlas.chart_count),
    )


def _signed_areas(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) signed UV areas (positive = counter-clockwise)."""
    t = uv[faces]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def _child(conn, atlas_fn: AtlasFunction, vertices, faces, resolution: int, padding: int) -> None:
    """Child-process entry: send ("ok", UVAtlas) or ("error", traceback text) to the parent."""
    try:
        result = ("ok", atlas_fn(vertices, faces, resolution, padding))
    except BaseException:  # everything goes back to the parent as text; the parent raises
        result = ("error", traceback.format_exc())
    conn.send(result)
    conn.close()


def unwrap(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    mesh_name: str,
    time_limit_s: float = 120.0,
    resolution: int = 1024,
    padding: int = 2,
    atlas_fn: AtlasFunction = xatlas_atlas,
) -> UVAtlas:
    """Unwrap a triangle mesh in a child process.

    vertices     : (V, 3) float, any frame (the result does not depend on placement or scale)
    faces        : (F, 3) int
    mesh_name    : used in error messages (the file, or the part of it)
    time_limit_s : wall-clock limit for the child, start-up included
    resolution   : packing resolution in texels; `padding` texels are kept between charts
    atlas_fn     : the function run in the child (must be importable, i.e. defined at module
                   level); tests inject crashing ones
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(
            f"unwrap needs vertices (V, 3) and faces (F, 3), got {vertices.shape} and "
            f"{faces.shape}: triangulate the mesh first"
        )
    what = f"{mesh_name} ({len(faces)} faces)"
    advice = "give the mesh its own UVs in a modelling tool, or clean it (merge vertices, remove "
    advice += "degenerate and non-manifold faces) and try again"
    ctx = multiprocessing.get_context("spawn")
    receiver, sender = ctx.Pipe(duplex=False)
    child = ctx.Process(
        target=_child, args=(sender, atlas_fn, vertices, faces, resolution, padding), daemon=True
    )
    child.start()
    sender.close()
    # Wait for the result or the child's end, whichever comes first. Waiting on the pipe alone is
    # not enough: a child that dies before unpickling its end never closes the parent's copy.
    ready = multiprocessing.connection.wait([receiver, child.sentinel], timeout=time_limit_s)
    message = None
    if ready:
        try:
            message = receiver.recv() if receiver.poll() else ("died", None)
        except EOFError:  # the child died before sending anything
            message = ("died", None)
    receiver.close()
    if message is None:
        child.kill()
        child.join()
        raise UnwrapError(
            f"xatlas did not finish unwrapping {what} within {time_limit_s:g} s: raise the time "
            f"limit, decimate the mesh, or {advice}"
        )
    child.join(timeout=10.0)
    status, payload = message
    if status == "error":
        raise UnwrapError(f"xatlas failed on {what}: {payload.strip().splitlines()[-1]}; {advice}")
    if status == "died":
        code = child.exitcode
        if code is not None and code < 0:
            raise UnwrapError(
                f"xatlas crashed ({signal.Signals(-code).name}) while unwrapping {what}: {advice}"
            )
        raise UnwrapError(f"the unwrapping process for {what} exited with code {code}: {advice}")
    atlas: UVAtlas = payload
    if atlas.faces.shape != faces.shape or len(atlas.uv) != len(atlas.vertex_map):
        raise UnwrapError(
            f"xatlas returned {atlas.faces.shape} faces and {len(atlas.uv)} UVs for "
            f"{len(atlas.vertex_map)} vertices on {what}; expected {faces.shape} faces: {advice}"
        )
    return atlas
