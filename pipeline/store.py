"""The content-addressed artifact store.

Layout under the store root (default `artifacts/`)::

    blobs/ab/<digest>             immutable file contents, read-only
    outputs/ab/<digest>/<name>    an output as its stage named it: a file, or a folder of files,
                                  hard links to the blobs (copies where links are not possible)
    runs/ab/<key>.json            one manifest per run, written last (temp file + rename)
    producers/ab/<digest>         the key of the run that produced an output digest (lineage)
    logs/ab/<key>.log             the log of the latest attempt of a run
    scratch/<key>/                resumable scratch of a run, removed after publication
    tmp/                          work folders of runs in progress (same filesystem: renames)
    locks/<key>.lock              per-key locks (see locks.py)
    dags/<name>.json              the latest run of every (stage instance, mesh) of a DAG
    views/<dag>/<mesh>/<instance>/<file>     readable links into outputs/, named as the stage
                                             names the output's file or folder
    pins.json                     keys kept by `gc` whatever DAGs reference
    cache/stat.json               digests of external files by (inode, size, mtime)
    cache/stages.json             stage declarations, parameters and code fingerprints, by the
                                  stat of their source files (see declarations.py)

An output record (in manifests and DAG states) is
``{"file": name, "kind": "file"|"dir", "digest": d, "files": [[relpath, digest, size,
mtime_ns, inode], ...]}`` — the stat fields let a restore verify an output with one `stat` per
file; a mismatch triggers a rehash and, if the content changed, a recompute.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from .hashing import StatCache, digest_file, tree_digest
from .locks import FileLock

SCHEMA = 1  # engine schema version: part of every cache key


class StoreError(RuntimeError):
    pass


def _shard(root: Path, name: str, suffix: str = "") -> Path:
    return Path(f"{root}/{name[:2]}/{name}{suffix}")


def atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


@dataclass(frozen=True)
class Problem:
    """One thing `verify` found wrong: the run it belongs to, the path in the store, and what."""

    run: str  # "instance@mesh (dag)", or "no run" for a blob no run uses
    path: str  # relative to the store root
    what: str  # "missing" | "corrupted"
    key: str | None  # the run's key

    def __str__(self) -> str:
        return f"{self.run}: {self.path} {self.what}"


@dataclass
class GcReport:
    manifests: int = 0
    blobs: int = 0
    outputs: int = 0
    bytes: int = 0
    other: int = 0
    kept_runs: int = 0
    paths: list[str] = field(default_factory=list)


class Store:
    def __init__(self, root: Path | str):
        self.root = Path(os.path.abspath(root))
        self._runs, self._outputs = f"{self.root}/runs", f"{self.root}/outputs"  # hot paths
        self.stat_cache = StatCache(self.root / "cache" / "stat.json")
        self._can_link: bool | None = None

    # --- paths ---------------------------------------------------------------------------
    @property
    def declarations_path(self) -> Path:
        """The declaration cache of the DAGs run on this store (`declarations.py`)."""
        return self.root / "cache" / "stages.json"

    def manifest_path(self, key: str) -> Path:
        return _shard(self.root / "runs", key, ".json")

    def log_path(self, key: str) -> Path:
        return _shard(self.root / "logs", key, ".log")

    def lock(self, key: str) -> FileLock:
        return FileLock(self.root / "locks" / f"{key}.lock")

    def scratch(self, key: str) -> Path:
        return self.root / "scratch" / key

    def progress_path(self, key: str) -> Path:
        return self.root / "tmp" / f"{key}.progress.json"

    def new_tmp(self, key: str) -> Path:
        """A fresh work folder for a run of `key`; call it holding the key's lock. Work folders
        that earlier, interrupted attempts of the same key left are removed first (no other
        process can be using them while the lock is held)."""
        for old in (self.root / "tmp").glob(f"{key}.*"):
            if old.is_dir():
                shutil.rmtree(old, ignore_errors=True)
        path = self.root / "tmp" / f"{key}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
        path.mkdir(parents=True)
        return path

    def blob_path(self, digest: str) -> Path:
        return _shard(self.root / "blobs", digest)

    def output_path(self, record: dict) -> Path:
        d = record["digest"]
        return Path(f"{self.root}/outputs/{d[:2]}/{d}/{record['file'].rstrip('/')}")

    # --- manifests -----------------------------------------------------------------------
    def read_manifest(self, key: str) -> dict | None:
        try:
            return json.loads(self.manifest_path(key).read_text())
        except FileNotFoundError:
            return None
        except ValueError:
            return None  # torn or garbage manifest: treat as absent, the run is redone

    def write_manifest(self, manifest: dict) -> int:
        path = self.manifest_path(manifest["key"])
        atomic_write(path, json.dumps(manifest, sort_keys=True))
        return path.stat().st_mtime_ns

    def valid_outputs(self, key: str, cached: dict | None = None,
                      discard: bool = True) -> dict | None:
        """The verified output records of run `key`, or None if it must be (re)computed.

        `cached` is a DAG-state entry {key, manifest_mtime_ns, outputs}; when it matches the
        manifest on disk, the manifest is not read again.
        """
        try:
            mtime = os.stat(f"{self._runs}/{key[:2]}/{key}.json").st_mtime_ns
        except FileNotFoundError:
            return None
        if cached and cached.get("key") == key and cached.get("manifest_mtime_ns") == mtime:
            outputs = cached["outputs"]
        else:
            manifest = self.read_manifest(key)
            if manifest is None:
                return None
            outputs = manifest["outputs"]
        for record in outputs.values():
            if not self.verify_record(record, discard=discard):
                return None
        return outputs

    def verify_record(self, record: dict, full: bool = False, discard: bool = True) -> bool:
        """Check an output against its record: one stat per file, a rehash where stats differ
        (or always, with full=True). A corrupted file is removed from the store unless
        `discard` is False (inspection reads only)."""
        d = record["digest"]
        base = f"{self._outputs}/{d[:2]}/{d}/{record['file'].rstrip('/')}"
        ok = True
        for rel, digest, size, mtime_ns, ino in record["files"]:
            path = f"{base}/{rel}" if rel else base
            try:
                st = os.stat(path)
            except FileNotFoundError:
                ok = False
                continue
            if not full and (st.st_size, st.st_mtime_ns, st.st_ino) == (size, mtime_ns, ino):
                continue
            if st.st_size != size or digest_file(Path(path)) != digest:
                if discard:
                    self._discard(Path(path), digest)
                ok = False
        return ok

    def _discard(self, path: Path, digest: str) -> None:
        for p in (path, self.blob_path(digest)):
            try:
                p.chmod(0o644)
                p.unlink()
            except FileNotFoundError:
                pass

    # --- publishing ----------------------------------------------------------------------
    def _link_or_copy(self, src: Path, dst: Path) -> None:
        if self._can_link is not False:
            try:
                os.link(src, dst)
                self._can_link = True
                return
            except OSError:
                self._can_link = False
        shutil.copy2(src, dst)

    def _put_blob(self, path: Path) -> str:
        digest = digest_file(path)
        blob = self.blob_path(digest)
        if blob.exists():
            path.unlink()
        else:
            blob.parent.mkdir(parents=True, exist_ok=True)
            path.chmod(0o444)
            os.replace(path, blob)
        return digest

    def has_blob(self, digest: str) -> bool:
        """Whether blob `digest` is in the store with that content (rehashed: a restore from a
        remote trusts only what it has checked)."""
        blob = self.blob_path(digest)
        return blob.is_file() and digest_file(blob) == digest

    def add_blob(self, path: Path, digest: str) -> bool:
        """Publish the file at `path` (under this store's tmp/) as blob `digest` if its content
        has that digest; otherwise delete it and return False. The check comes before the blob
        is visible, so a truncated or corrupt download is never published."""
        if digest_file(path) != digest:
            path.unlink()
            return False
        blob = self.blob_path(digest)
        blob.parent.mkdir(parents=True, exist_ok=True)
        path.chmod(0o444)
        os.replace(path, blob)
        return True

    def link_output(self, record: dict) -> dict:
        """Lay out an output under outputs/ from blobs already in the store (an output restored
        from a remote): each of its files that is not its blob is linked (or copied) from it by
        temp file + rename, so a file present is always whole. Returns the record with this
        store's stat fields."""
        base = self.output_path(record)
        if record["kind"] == "dir":
            base.mkdir(parents=True, exist_ok=True)  # an empty folder output has no files
        files = []
        for rel, digest, *_ in record["files"]:
            path = base / rel if rel else base
            blob = self.blob_path(digest)
            if not (path.is_file() and os.path.samefile(path, blob)):
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
                self._link_or_copy(blob, tmp)
                os.replace(tmp, path)
            st = path.stat()
            files.append([rel, digest, st.st_size, st.st_mtime_ns, st.st_ino])
        return {**record, "files": files}

    def publish_outputs(self, outdir: Path, declared: dict[str, str]) -> dict[str, dict]:
        """Move the declared outputs written in `outdir` into the store; return their records."""
        records: dict[str, dict] = {}
        for name, filename in declared.items():
            src = outdir / filename.rstrip("/")
            if filename.endswith("/"):
                files = []
                for dirpath, dirnames, filenames in os.walk(src):
                    dirnames.sort()
                    for fname in sorted(filenames):
                        p = Path(dirpath) / fname
                        files.append((p.relative_to(src).as_posix(), self._put_blob(p)))
                digest = tree_digest(files)
                record = {"file": filename, "kind": "dir", "digest": digest}
                target = self.output_path(record)
                if not target.exists():
                    stage_dir = target.parent / f".{uuid.uuid4().hex[:8]}.tmp"
                    for rel, d in files:
                        dst = stage_dir / rel
                        dst.parent.mkdir(parents=True, exist_ok=True)
                        self._link_or_copy(self.blob_path(d), dst)
                    (stage_dir).mkdir(parents=True, exist_ok=True)
                    try:
                        os.rename(stage_dir, target)
                    except OSError:  # published concurrently by another run
                        shutil.rmtree(stage_dir, ignore_errors=True)
                stats = []
                for rel, d in files:
                    st = (target / rel).stat()
                    stats.append([rel, d, st.st_size, st.st_mtime_ns, st.st_ino])
                record["files"] = stats
            else:
                digest = self._put_blob(src)
                record = {"file": filename, "kind": "file", "digest": digest}
                target = self.output_path(record)
                if not target.exists():
                    target.parent.mkdir(parents=True, exist_ok=True)
                    tmp = target.with_name(f".{uuid.uuid4().hex[:8]}.tmp")
                    self._link_or_copy(self.blob_path(digest), tmp)
                    os.replace(tmp, target)
                st = target.stat()
                record["files"] = [["", digest, st.st_size, st.st_mtime_ns, st.st_ino]]
            records[name] = record
        return records

    def record_producer(self, digest: str, key: str) -> None:
        path = _shard(self.root / "producers", digest)
        try:
            if path.read_text() == key:
                return
        except FileNotFoundError:
            pass
        atomic_write(path, key)

    def producer_of(self, digest: str) -> str | None:
        try:
            return _shard(self.root / "producers", digest).read_text().strip()
        except FileNotFoundError:
            return None

    def digest_of_path(self, path: Path) -> str | None:
        """The output digest a path inside the store (outputs/ or views/) stands for."""
        real = Path(os.path.realpath(path))
        try:
            rel = real.relative_to(self.root / "outputs")
        except ValueError:
            return None
        parts = rel.parts
        return parts[1] if len(parts) >= 3 else None

    # --- DAG states and views ------------------------------------------------------------
    def dag_state_path(self, dag: str) -> Path:
        return self.root / "dags" / f"{dag}.json"

    def read_dag_state(self, dag: str) -> dict:
        try:
            return json.loads(self.dag_state_path(dag).read_text())
        except (FileNotFoundError, ValueError):
            return {"dag": dag, "nodes": {}}

    def write_dag_state(self, dag: str, state: dict) -> None:
        atomic_write(self.dag_state_path(dag), json.dumps(state, sort_keys=True))

    def dag_states(self) -> list[dict]:
        states = []
        for path in sorted((self.root / "dags").glob("*.json")):
            try:
                states.append(json.loads(path.read_text()))
            except ValueError:
                continue
        return states

    def update_view(self, dag: str, mesh: str, instance: str, name: str, record: dict) -> Path:
        link = self.root / "views" / dag / mesh / instance / name
        target = os.path.relpath(self.output_path(record), link.parent)
        try:
            if os.readlink(link) == target:
                return link
        except OSError:
            pass
        link.parent.mkdir(parents=True, exist_ok=True)
        tmp = link.with_name(f".{name}.{uuid.uuid4().hex[:8]}")
        os.symlink(target, tmp)
        os.replace(tmp, link)
        return link

    # --- pins ----------------------------------------------------------------------------
    def pins(self) -> dict[str, str]:
        try:
            return json.loads((self.root / "pins.json").read_text())
        except (FileNotFoundError, ValueError):
            return {}

    def set_pin(self, key: str, note: str | None) -> None:
        with FileLock(self.root / "locks" / "pins.lock"):
            pins = self.pins()
            if note is None:
                pins.pop(key, None)
            else:
                pins[key] = note
            atomic_write(self.root / "pins.json", json.dumps(pins, indent=1, sort_keys=True))

    # --- gc and verify -------------------------------------------------------------------
    def all_manifest_keys(self) -> list[str]:
        return sorted(p.stem for p in (self.root / "runs").glob("*/*.json"))

    def gc(self, dry_run: bool = False) -> GcReport:
        """Delete what neither a DAG's latest runs nor a pin reference.

        Latest runs are kept as they are (their inputs are other latest runs' outputs, by
        content); pinned runs are kept with their whole lineage.
        """
        report = GcReport()
        kept: set[str] = set()
        kept_digests: set[str] = set()
        kept_outputs: set[str] = set()

        def keep(key: str, lineage: bool) -> None:
            todo = [key]
            while todo:
                key = todo.pop()
                manifest = None if key in kept else self.read_manifest(key)
                if manifest is None:
                    continue
                kept.add(key)
                for record in manifest["outputs"].values():
                    kept_outputs.add(record["digest"])
                    kept_digests.update(f[1] for f in record["files"])
                if lineage:
                    for entry in manifest.get("inputs", {}).values():
                        if isinstance(entry, dict):
                            todo.extend(entry.get("keys", {}).values())

        for key in self.pins():
            keep(key, lineage=True)
        for state in self.dag_states():
            for node in state.get("nodes", {}).values():
                keep(node["key"], lineage=False)
        report.kept_runs = len(kept)

        def remove(path: Path, counter: str) -> None:
            size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) \
                if path.is_dir() else path.lstat().st_size
            setattr(report, counter, getattr(report, counter) + 1)
            report.bytes += size
            report.paths.append(str(path.relative_to(self.root)))
            if dry_run:
                return
            if path.is_dir() and not path.is_symlink():
                for f in path.rglob("*"):
                    if f.is_file():
                        f.chmod(stat.S_IWUSR | stat.S_IRUSR)
                shutil.rmtree(path)
            else:
                path.unlink()

        for key in self.all_manifest_keys():
            if key not in kept:
                remove(self.manifest_path(key), "manifests")
                if self.log_path(key).exists():
                    remove(self.log_path(key), "other")
        for path in sorted((self.root / "outputs").glob("*/*")):
            if path.name not in kept_outputs and not path.name.startswith("."):
                remove(path, "outputs")
        for path in sorted((self.root / "blobs").glob("*/*")):
            if path.name not in kept_digests:
                remove(path, "blobs")
        for path in sorted((self.root / "producers").glob("*/*")):
            if path.name not in kept_outputs:
                remove(path, "other")
        now = time.time()
        for path in sorted((self.root / "tmp").glob("*")):
            key = path.name.split(".")[0]
            lock = self.lock(key)  # a killed run's lock stays behind: its dead holder holds none
            if (not lock.path.exists() or lock.is_stale()) and now - path.stat().st_mtime > 3600:
                remove(path, "other")
        views = self.root / "views"
        if views.is_dir():
            for link in sorted(views.rglob("*")):
                if link.is_symlink() and not link.exists():
                    remove(link, "other")
        return report

    def verify(self, repair: bool = False) -> list[Problem]:
        """Check every published output of every run (present, size, content) and every blob
        (content); return the problems. With `repair`, remove what is bad: the damaged files
        and blobs, and the manifests of the runs they belong to, so the next run redoes exactly
        those (and a second verify finds nothing)."""
        bad_blobs = {p.name for p in sorted((self.root / "blobs").glob("*/*"))
                     if digest_file(p) != p.name}
        problems, used = [], set()
        for key in self.all_manifest_keys():
            manifest = self.read_manifest(key)
            if manifest is None:
                continue
            run = f"{manifest['instance']}@{manifest.get('mesh') or '*'} ({manifest['dag']})"
            damaged = []
            for record in manifest["outputs"].values():
                base = self.output_path(record)
                for rel, digest, size, *_ in record["files"]:
                    used.add(digest)
                    path = base / rel if rel else base
                    blob = self.blob_path(digest)
                    linked = blob.is_file() and path.is_file() and os.path.samefile(path, blob)
                    if not path.is_file():
                        what = "missing"
                    elif path.stat().st_size != size or digest in bad_blobs or not (
                            linked or digest_file(path) == digest):  # a link: hashed above
                        what = "corrupted"
                    else:
                        continue
                    damaged.append((path, digest))
                    problems.append(Problem(run, str(path.relative_to(self.root)), what, key))
            if repair and damaged:
                for path, digest in damaged:
                    self._discard(path, digest)
                self.manifest_path(key).unlink(missing_ok=True)
        for digest in sorted(bad_blobs - used):
            problems.append(Problem("no run", str(self.blob_path(digest).relative_to(self.root)),
                                    "corrupted", None))
            if repair:
                self._discard(self.blob_path(digest), digest)
        return problems

