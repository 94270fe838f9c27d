"""Patch shards: writing and reading the training data of `build_patches` (an I/O module).

Layout of a `patch_shards` folder::

    index.json               format, version, patch and reference sizes, field table, and per
                             split the views: [{"view", "shard", "count"}]
    train/view-0003.tar      one WebDataset shard per view (training batches never mix views)
    eval/view-0007.tar

A shard holds one sample per patch, key "<view>_p<index>", with members
    albedo.npy     (H, W, 3) float16, linear albedo, 0 where not known
    known.npy      (H, W) uint8 {0, 1}, ground truth exists (partial-texture alpha x coverage)
    coverage.npy   (H, W) uint8 {0, 1}, the pixel hits the mesh
    normals.npy    (H, W, 3) float16, camera-frame unit normals (facing the camera = +Z)
    positions.npy  (H, W, 3) float16, position relative to the centre pixel's point, rotated
                   into the camera frame, world units of the unit-cube mesh
    meta.json      the local camera, its sampled face, point, distance and field of view
and one sample "<view>_reference" with reference.npy, (r, r, 3) float16, the de-lit view
downsampled (the batch's global condition). Tar entries carry a fixed time (0) and owner, so
equal data gives byte-identical shards.

`PatchShards(folder).batch(split, seed, step, size)` draws a batch from one view as a function of
(seed, step) only, so an interrupted training resumes exactly where it stopped. `ShardSet`
does the same over the patch shards of many meshes (pretraining).
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT, VERSION = "gloss.patch_shards", 1
FIELDS = {
    "albedo": ("float16", 3, "linear albedo, 0 where not known"),
    "known": ("uint8", 1, "{0, 1} ground truth exists"),
    "coverage": ("uint8", 1, "{0, 1} pixel hits the mesh"),
    "normals": ("float16", 3, "camera-frame unit normals, +Z faces the camera"),
    "positions": ("float16", 3, "relative to the centre pixel's point, camera frame"),
}


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def write_view_shard(path: str | os.PathLike, view: str, patches: dict[str, np.ndarray],
                     metas: list[dict], reference: np.ndarray) -> int:
    """Write one view's patches as a WebDataset shard; returns the number of patches.

    patches   : FIELDS name -> (N, H, W[, C]) array (converted to the stored dtype)
    metas     : N JSON-ready dicts
    reference : (r, r, 3) float linear reference view
    """
    import webdataset as wds

    from stages.io.atomic import atomic_path

    n = len(metas)
    for name, (_, channels, _) in FIELDS.items():
        a = patches[name]
        if a.shape[0] != n or (a.ndim == 4) != (channels > 1):
            raise ValueError(f"{name} must be (N={n}, H, W{', C' if channels > 1 else ''}), "
                             f"got {a.shape}")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        writer = wds.TarWriter(f, user="gloss", group="gloss", mtime=0.0, encoder=False)
        writer.write({"__key__": f"{view}_reference",
                      "reference.npy": _npy(reference.astype(np.float16))})
        for i in range(n):
            sample = {"__key__": f"{view}_p{i:05d}",
                      "meta.json": json.dumps(metas[i], sort_keys=True).encode()}
            for name, (dtype, _, _) in FIELDS.items():
                sample[f"{name}.npy"] = _npy(patches[name][i].astype(dtype))
            writer.write(sample)
        writer.close()
    return n


def write_index(folder: str | os.PathLike, splits: dict[str, list[dict]], patch_size: int,
                reference_size: int) -> None:
    from stages.io.artifacts import write_json

    write_json(Path(folder) / "index.json", {
        "format": FORMAT, "version": VERSION, "patch_size": patch_size,
        "reference_size": reference_size, "splits": splits,
        "fields": {k: {"dtype": d, "channels": c, "meaning": m} for k, (d, c, m) in
                   FIELDS.items()}})


@dataclass(frozen=True)
class ViewPatches:
    """All patches of one view in memory, in their stored dtypes (float16 / uint8) to keep a
    whole dataset in memory; `PatchShards.patch_batch` converts the patches it picks to float32.
    (N, H, W, C) / (N, H, W)."""

    albedo: np.ndarray
    known: np.ndarray
    coverage: np.ndarray
    normals: np.ndarray
    positions: np.ndarray
    reference: np.ndarray
    metas: list[dict]


class PatchShards:
    """Random access to a patch_shards folder; every view read stays in memory (about 20 KB per
    32 px patch), so a training run reads each shard once."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        index_path = self.folder / "index.json"
        if not index_path.is_file():
            raise FileNotFoundError(f"{self.folder} is not a patch_shards folder (no index.json):"
                                    " run build_patches")
        self.index = json.loads(index_path.read_text())
        if (self.index.get("format"), self.index.get("version")) != (FORMAT, VERSION):
            raise ValueError(f"{index_path} is {self.index.get('format')} v"
                             f"{self.index.get('version')}, expected {FORMAT} v{VERSION}: "
                             "re-run build_patches")
        self._cache: dict[str, ViewPatches] = {}

    @property
    def patch_size(self) -> int:
        return int(self.index["patch_size"])

    def views(self, split: str) -> list[dict]:
        entries = self.index["splits"].get(split, [])
        return [e for e in entries if e["count"] > 0]

    def load_view(self, shard: str) -> ViewPatches:
        """All patches of one shard, read once (WebDataset's layout: members "<key>.<field>"
        in sample order) with the standard library's tar reader, three times faster here
        than WebDataset's decoding pipeline for a whole shard."""
        if shard in self._cache:
            return self._cache[shard]
        import tarfile

        samples: dict[str, dict] = {}
        with tarfile.open(self.folder / shard) as tar:
            for member in tar:
                key, _, field = member.name.partition(".")
                data = tar.extractfile(member).read()
                value = json.loads(data) if field == "meta.json" else np.load(io.BytesIO(data))
                samples.setdefault(key, {})[field] = value
        reference = next((v["reference.npy"] for v in samples.values() if "reference.npy" in v),
                         None)
        patches = [v for v in samples.values() if "meta.json" in v]
        if reference is None or not patches:
            raise ValueError(f"shard {shard} has no reference or no patches: rebuild it")
        view = ViewPatches(**{name: np.stack([v[f"{name}.npy"] for v in patches])
                              for name in FIELDS},
                           reference=reference.astype(np.float32),
                           metas=[v["meta.json"] for v in patches])
        self._cache[shard] = view
        return view

    def choose(self, split: str, seed: int, step: int, size: int) -> tuple[str, np.ndarray]:
        """(shard, patch indices) of the batch at `step`: a function of (seed, step) only."""
        views = self.views(split)
        if not views:
            raise ValueError(f"no {split!r} patches in {self.folder}: build_patches made none "
                             "for that split")
        rng = np.random.default_rng([seed, step])
        entry = views[int(rng.integers(len(views)))]
        count = entry["count"]
        picks = rng.choice(count, size=size, replace=count < size)
        return entry["shard"], np.sort(picks)

    def batch(self, split: str, seed: int, step: int, size: int):
        """The PatchBatch of `size` patches of one view at training step `step`."""
        shard, picks = self.choose(split, seed, step, size)
        return self.patch_batch(self.load_view(shard), picks)

    @staticmethod
    def patch_batch(view: ViewPatches, picks: np.ndarray):
        import torch

        from stages.model.batch import PatchBatch

        def nchw(a: np.ndarray) -> torch.Tensor:
            a = a[picks].astype(np.float32)
            a = a[:, None] if a.ndim == 3 else a.transpose(0, 3, 1, 2)
            return torch.from_numpy(np.ascontiguousarray(a))

        return PatchBatch(albedo=nchw(view.albedo), known=nchw(view.known),
                          coverage=nchw(view.coverage), normals=nchw(view.normals),
                          positions=nchw(view.positions),
                          reference=torch.from_numpy(np.ascontiguousarray(
                              view.reference.transpose(2, 0, 1))))


class ShardSet:
    """The patch shards of several meshes as one training source, with PatchShards' interface:
    `batch(split, seed, step, size)` picks one view uniformly among every mesh's views of the
    split (so a batch never mixes meshes or views) as a function of (seed, step) only.

    folders : mesh id -> patch_shards folder; all must share one patch size
    """

    def __init__(self, folders: Mapping[str, str | os.PathLike]):
        if not folders:
            raise ValueError("ShardSet needs at least one patch_shards folder, got none")
        self.meshes = {m: PatchShards(f) for m, f in sorted(folders.items())}
        sizes = {m: s.patch_size for m, s in self.meshes.items()}
        if len(set(sizes.values())) > 1:
            raise ValueError(f"the meshes' patches differ in size ({sizes}): build every mesh's "
                             "patches with one patch_size")

    @property
    def patch_size(self) -> int:
        return next(iter(self.meshes.values())).patch_size

    def views(self, split: str) -> list[dict]:
        """Every mesh's views of `split`, each entry with its "mesh"."""
        return [{**e, "mesh": m} for m, s in self.meshes.items() for e in s.views(split)]

    def batch(self, split: str, seed: int, step: int, size: int):
        views = self.views(split)
        if not views:
            raise ValueError(f"no {split!r} patches in any of {len(self.meshes)} meshes' shards")
        rng = np.random.default_rng([seed, step])
        entry = views[int(rng.integers(len(views)))]
        picks = np.sort(rng.choice(entry["count"], size=size, replace=entry["count"] < size))
        shards = self.meshes[entry["mesh"]]
        return shards.patch_batch(shards.load_view(entry["shard"]), picks)
