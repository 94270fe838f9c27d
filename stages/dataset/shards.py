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
    prior.npy      (H, W, 3) float16, the surface prior: the view's partial texture filled by
                   `stages.baselines.surface_knn.held_out_prior` (known texels predicted from
                   other spatial blocks), rendered like the albedo; 0 off the mesh
    features.npy   (H, W, 5) float16, the surface features of the pixel's point
                   (`stages.views.features.conditioning_features`: convexity fine and coarse,
                   occlusion, up-facing, height, in [-1, 1]); 0 off the mesh
    meta.json      the local camera, its sampled face, point, distance and field of view
and one sample "<view>_reference" with reference.npy, (r, r, 3) float16, the de-lit view
downsampled (the batch's global condition). Tar entries carry a fixed time (0) and owner, so
equal data gives byte-identical shards.

`PatchShards(folder).batch(split, seed, step, size, selection)` draws a batch from one view as a
function of (seed, step) only, so an interrupted training resumes exactly where it stopped.
`ShardSet` does the same over the patch shards of many meshes (pretraining). A batch is `size`
patches of the view at random (`selection="random"`), or an anchor patch at random and the
patches of most similar local geometry that do not overlap it (`"geometry"`, `geometry_picks`):
the batch a completion sees, targets with references chosen by geometry, so the batch attention
and retrieval meet geometric matches in training too. With `prior=k` the batch carries a prior
for its patches' holes: `prior_kind="surface"` the stored surface prior (what `complete` shows by
default), `"geometry"` the geometry prior (`stages.baselines.geometry_nn.geometry_prior`, what
`fill` shows) of k of the view's other patches: none of the batch (their hidden pixels must not
come back as another patch's prior) and none overlapping the patch, as a completion's brush lies
apart from its targets; `"mixed"` one of the two per batch, each with probability 1/2. With
`prior_dropout` > 0 that share of the batches carries no prior, so their holes show the patch's
mean kept colour and their colours can only come from the batch's other patches and reference.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from stages.apps.references import Features
from stages.baselines.geometry_nn import PriorSources, geometry_prior, prior_sources

FORMAT, VERSION = "gloss.patch_shards", 3
FIELDS = {
    "albedo": ("float16", 3, "linear albedo, 0 where not known"),
    "known": ("uint8", 1, "{0, 1} ground truth exists"),
    "coverage": ("uint8", 1, "{0, 1} pixel hits the mesh"),
    "normals": ("float16", 3, "camera-frame unit normals, +Z faces the camera"),
    "positions": ("float16", 3, "relative to the centre pixel's point, camera frame"),
    "prior": ("float16", 3, "surface prior: held-out surface_knn fill, 0 off the mesh"),
    "features": ("float16", 5, "surface features in [-1, 1] (conditioning_features)"),
}
PRIOR_KINDS = ("surface", "geometry", "mixed")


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
    prior: np.ndarray
    features: np.ndarray
    reference: np.ndarray
    metas: list[dict]

    @cached_property
    def descriptors(self) -> np.ndarray:
        """(N, 13) `geometry_descriptors` of the patches, computed once."""
        return geometry_descriptors(self.normals, self.coverage)

    def apart(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), N) bool: patch j does not overlap patch rows[i] (their surface points lie
        farther apart than the two footprints' half-widths)."""
        points = np.array([m["point"] for m in self.metas], dtype=np.float64)
        half = np.array([m["distance"] * np.tan(m["fov"] / 2) for m in self.metas])
        gap = np.linalg.norm(points[rows][:, None] - points[None], axis=2)
        return gap > half[rows][:, None] + half[None]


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
        self._sources: dict[str, PriorSources] = {}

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

    def prior_sources(self, shard: str) -> PriorSources:
        """The view's patches turned and described for `geometry_prior`, made once."""
        if shard not in self._sources:
            v = self.load_view(shard)
            self._sources[shard] = prior_sources(v.albedo, v.known, v.normals, v.coverage)
        return self._sources[shard]

    def batch(self, split: str, seed: int, step: int, size: int, selection: str = "random",
              prior: int = 0, prior_kind: str = "surface", prior_dropout: float = 0.0):
        """The PatchBatch of `size` patches of one view at training step `step`, with a prior
        in the holes when `prior` > 0 (`prior_kind` "surface": the stored one; "geometry": that
        of `prior` source patches each; "mixed": either, drawn per batch), except in a share
        `prior_dropout` of the batches."""
        views = self.views(split)
        if not views:
            raise ValueError(f"no {split!r} patches in {self.folder}: build_patches made none "
                             "for that split")
        rng = np.random.default_rng([seed, step])
        return self.view_batch(views[int(rng.integers(len(views)))]["shard"], rng, size,
                               selection, prior, prior_kind, prior_dropout)

    def view_batch(self, shard: str, rng: np.random.Generator, size: int, selection: str,
                   prior: int, prior_kind: str, prior_dropout: float = 0.0):
        if prior_kind not in PRIOR_KINDS:
            raise ValueError(f"unknown prior kind {prior_kind!r}: use one of {PRIOR_KINDS}")
        if not 0.0 <= prior_dropout <= 1.0:
            raise ValueError(f"prior_dropout is a share of batches: give 0 to 1, not "
                             f"{prior_dropout}")
        view = self.load_view(shard)
        picks = pick_patches(view, rng, size, selection)
        batch = self.patch_batch(view, picks)
        # (the draw only when asked, so a run without dropout keeps its batches)
        if not prior or (prior_dropout and rng.random() < prior_dropout):
            return batch
        if prior_kind == "mixed":
            prior_kind = PRIOR_KINDS[int(rng.integers(2))]
        if prior_kind == "surface":
            return dataclasses.replace(batch, prior=torch_nchw(view.prior[picks]),
                                       prior_weight=torch_nchw(view.coverage[picks]))
        sources = self.prior_sources(shard)
        target = Features(sources.features.vectors[picks], sources.features.valid[picks])
        colour, weight = geometry_prior(target, sources, prior, prior_allowed(view, picks))
        return dataclasses.replace(
            batch, prior=torch_nchw(colour), prior_weight=torch_nchw(weight))

    @staticmethod
    def patch_batch(view: ViewPatches, picks: np.ndarray):
        import torch

        from stages.model.batch import PatchBatch

        def nchw(a: np.ndarray) -> torch.Tensor:
            return torch_nchw(a[picks])

        return PatchBatch(albedo=nchw(view.albedo), known=nchw(view.known),
                          coverage=nchw(view.coverage), normals=nchw(view.normals),
                          positions=nchw(view.positions), features=nchw(view.features),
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

    def batch(self, split: str, seed: int, step: int, size: int, selection: str = "random",
              prior: int = 0, prior_kind: str = "surface", prior_dropout: float = 0.0):
        views = self.views(split)
        if not views:
            raise ValueError(f"no {split!r} patches in any of {len(self.meshes)} meshes' shards")
        rng = np.random.default_rng([seed, step])
        entry = views[int(rng.integers(len(views)))]
        return self.meshes[entry["mesh"]].view_batch(entry["shard"], rng, size, selection, prior,
                                                     prior_kind, prior_dropout)


SELECTIONS = ("random", "geometry")


def pick_patches(view: ViewPatches, rng: np.random.Generator, size: int,
                 selection: str) -> np.ndarray:
    """Sorted indices of `size` patches of `view` (with repeats only when it has fewer)."""
    count = len(view.metas)
    if selection == "random":
        return np.sort(rng.choice(count, size=size, replace=count < size))
    if selection == "geometry":
        return geometry_picks(view, rng, size)
    raise ValueError(f"unknown batch selection {selection!r}: use one of {SELECTIONS}")


def prior_allowed(view: ViewPatches, picks: np.ndarray) -> np.ndarray:
    """(len(picks), N) bool: the view's patches each picked patch may take its geometry prior
    from: not one of the batch, and not overlapping it."""
    allowed = view.apart(picks)
    allowed[:, picks] = False
    return allowed


def torch_nchw(a: np.ndarray):
    """(B, H, W) or (B, H, W, C) array -> (B, C, H, W) float32 torch tensor."""
    import torch

    a = a[:, None] if a.ndim == 3 else a.transpose(0, 3, 1, 2)
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def geometry_picks(view: ViewPatches, rng: np.random.Generator, size: int) -> np.ndarray:
    """An anchor patch at random and the `size - 1` patches nearest to it by
    `geometry_descriptors` among those that do not overlap it (as a completion's references and
    targets); random patches make up the rest when too few are left. Sorted indices."""
    count = len(view.metas)
    anchor = int(rng.integers(count))
    apart = view.apart(np.array([anchor]))[0]
    distance = np.linalg.norm(view.descriptors - view.descriptors[anchor], axis=1)
    order = [int(i) for i in np.argsort(distance, kind="stable") if apart[i]][: size - 1]
    rest = np.setdiff1d(np.arange(count), [anchor, *order])
    need = size - 1 - len(order)
    if need > 0:
        extra = rng.choice(rest if len(rest) else np.arange(count), size=need,
                           replace=len(rest) < need)
        order += [int(i) for i in extra]
    return np.sort(np.array([anchor, *order]))


def geometry_descriptors(normals: np.ndarray, coverage: np.ndarray) -> np.ndarray:
    """Per patch, statistics of its camera-frame normals that a turn about the view axis leaves
    unchanged: over blocks of 4, 8 and 16 px, the mean over covered blocks of the mean normal's
    z and xy length and of the spread along z and in xy, and the covered share; each column
    divided by its spread over the patches (so every statistic weighs alike).

    normals  : (N, H, W, 3) camera frame, H and W multiples of 16
    coverage : (N, H, W) {0, 1}
    returns (N, 13) float64
    """
    n = normals.astype(np.float64)
    c = coverage.astype(np.float64)[..., None]
    count, h, w, _ = n.shape
    columns = [c.mean((1, 2, 3))]
    for k in (4, 8, 16):
        shape = (count, h // k, k, w // k, k)
        mass = c.reshape(*shape, 1).sum((2, 4))
        first = (n * c).reshape(*shape, 3).sum((2, 4)) / np.maximum(mass, 1e-9)
        second = (n**2 * c).reshape(*shape, 3).sum((2, 4)) / np.maximum(mass, 1e-9)
        spread = np.sqrt(np.maximum(second - first**2, 0.0))
        valid = (mass[..., 0] >= k * k / 2).astype(np.float64)
        blocks = np.maximum(valid.sum((1, 2)), 1.0)
        for x in (first[..., 2], np.hypot(first[..., 0], first[..., 1]), spread[..., 2],
                  np.hypot(spread[..., 0], spread[..., 1])):
            columns.append((x * valid).sum((1, 2)) / blocks)
    d = np.stack(columns, 1)
    return d / np.maximum(d.std(0), 1e-9)
