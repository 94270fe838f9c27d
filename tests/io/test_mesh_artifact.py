"""The prepared-mesh artifact: a lossless round trip, identical bytes for identical input, and
clear errors for a missing or foreign folder."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from stages.geometry.prepare import SourceMesh, SourcePart, prepare_mesh
from stages.io.mesh_artifact import load_prepared, save_prepared


@pytest.fixture(scope="module")
def prepared():
    """Two materials (so a composited atlas and a tile table), one with a normal map."""
    rng = np.random.default_rng(1)
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = v[:, :2] * 0.9 + 0.05
    normals = np.dstack([np.zeros((8, 8, 2)), np.ones((8, 8))])
    parts = (
        SourcePart("a", v, f, uv, base_color={1001: rng.random((8, 8, 3))}),
        SourcePart(
            "b", v + 2, f, uv, base_color={1001: rng.random((8, 8, 3))}, normal_map={1001: normals}
        ),
    )
    return prepare_mesh(SourceMesh("two.obj", parts), atlas_size=64)


def test_round_trip_keeps_every_array_and_field(prepared, tmp_path):
    save_prepared(tmp_path / "prep", prepared)
    back = load_prepared(tmp_path / "prep")
    for name in ("vertices", "faces", "uv", "normal_map"):
        assert np.array_equal(getattr(back.mesh, name), getattr(prepared.mesh, name))
    for name in ("source_part", "source_face", "transform", "texture", "face_tile"):
        assert np.array_equal(getattr(back, name), getattr(prepared, name))
    assert back.tiles == prepared.tiles and back.report == prepared.report
    for a, b in zip(back.parts, prepared.parts, strict=True):
        assert (a.material, a.unwrapped) == (b.material, b.unwrapped)
        assert all(
            np.array_equal(getattr(a, n), getattr(b, n)) for n in ("vertices", "faces", "uv")
        )
    assert (back.up_axis, back.meters_per_unit) == ("Y", 1.0)
    assert json.loads((tmp_path / "prep" / "report.json").read_text())["tiles"] == 2


def test_identical_input_gives_identical_bytes_at_any_time(prepared, tmp_path, monkeypatch):
    save_prepared(tmp_path / "first", prepared)
    later = time.time() + 86400 * 3
    monkeypatch.setattr(time, "time", lambda: later)  # zip timestamps would change with this
    save_prepared(tmp_path / "second", prepared)
    for name in ("arrays.npz", "prepared.json", "report.json"):
        assert (tmp_path / "first" / name).read_bytes() == (tmp_path / "second" / name).read_bytes()


def test_missing_or_foreign_folders_are_explained(prepared, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"holds no prepared mesh .* run the prepare_mesh"):
        load_prepared(tmp_path / "nothing")
    save_prepared(tmp_path / "prep", prepared)
    meta = tmp_path / "prep" / "prepared.json"
    meta.write_text(meta.read_text().replace('"version": 1', '"version": 0'))
    with pytest.raises(
        ValueError, match=r"version 0, expected gloss.prepared_mesh version 1: re-run"
    ):
        load_prepared(tmp_path / "prep")
