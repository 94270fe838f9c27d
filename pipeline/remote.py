"""A shared remote cache of runs: the store's blobs and manifests on an object store (fsspec).

A remote is an fsspec URL: a local or mounted folder (`/shared/gloss-cache`,
`file:///shared/gloss-cache`) or an S3-compatible bucket (`s3://bucket/prefix`, endpoint and
credentials from the usual settings: `AWS_ENDPOINT_URL_S3` / `AWS_ENDPOINT_URL` or
`FSSPEC_S3_ENDPOINT_URL`, `AWS_ACCESS_KEY_ID` / `AWS_SECRET_ACCESS_KEY`). It holds, under its
root, the same content-addressed layout as the local store::

    blobs/ab/<digest>      file contents, named by their blake3 digest
    runs/ab/<key>.json     one manifest per run, uploaded after all of its blobs
    tmp/<name>             uploads in progress (invisible as blobs or runs)

Uploads go to a temporary key and are moved to their final key only once whole, so an upload
interrupted half-way is never visible as a blob, and a manifest on the remote means its blobs are
there. Downloads land in the local store's tmp/ and are published as blobs only after their
digest is checked: a truncated or corrupt download is discarded and its run is recomputed. The
blobs of one run move `transfers` at a time (threads: an S3 request waits on the network far
longer than on this process), its manifest after all of them.

The remote is read through by `gloss run --remote URL` (a run that the local store lacks, or
whose files there are missing or bad, is restored from the remote before it would be computed),
and written only by `gloss push`: a `gloss run` never uploads.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from .store import Store

TRANSFERS = 8  # blobs of one run moved at once (within botocore's pool of 10 connections)
FIX = ("check the URL (a folder, file:///path or s3://bucket/prefix; the bucket must exist), "
       "the S3 endpoint (AWS_ENDPOINT_URL_S3, AWS_ENDPOINT_URL or FSSPEC_S3_ENDPOINT_URL) and "
       "the credentials (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY)")


class RemoteError(RuntimeError):
    """The remote cannot be used (bad URL, unreachable, refused, or a transfer failed)."""


def _options(protocol: str) -> dict[str, Any]:
    """fsspec options per protocol (fresh dicts: botocore edits the one it is given). S3 uses
    botocore's standard retry mode (3 attempts in all) with 10 s to connect, so an unreachable
    endpoint is reported in seconds (the legacy default, 5 attempts, takes about 10 s); a local
    folder creates sub-folders as keys are written."""
    if protocol == "file":
        return {"auto_mkdir": True}
    if protocol in ("s3", "s3a"):
        return {"config_kwargs": {"connect_timeout": 10,
                                  "retries": {"mode": "standard", "total_max_attempts": 3}}}
    return {}


def _files(manifest: dict) -> Iterator[tuple[str, int]]:
    """(digest, size) of every file of every output of a run manifest."""
    for record in manifest["outputs"].values():
        for _, digest, size, *_ in record["files"]:
            yield digest, size


@dataclass
class Transfer:
    """What a push or a restore moved: runs, blobs and their bytes; and what it could not."""

    runs: int = 0
    blobs: int = 0
    bytes: int = 0
    present: int = 0  # runs the other side already held
    problems: list[str] = field(default_factory=list)

    def counts(self) -> str:
        return f"{self.runs} runs ({self.blobs} blobs, {self.bytes:,} bytes)"


class Fetched(NamedTuple):
    """One blob download: its bytes, and why it failed (None: published; "missing" on the
    remote; "bad": its content does not match its digest; "broken": the transport failed)."""

    digest: str
    bytes: int
    why: str | None
    error: str = ""


class Remote:
    """The remote cache at `url`. Opening it checks that it can be reached (RemoteError if not);
    `holds_runs` says whether anything was pushed there yet. `transfers`: blobs of one run
    uploaded or downloaded at once (1: one after the other)."""

    def __init__(self, url: str, transfers: int = TRANSFERS):
        import fsspec  # here, not at import: `gloss run` without a remote does not load it
        from fsspec.utils import get_protocol

        if transfers < 1:
            raise ValueError(f"transfers must be at least 1, got {transfers}")
        self.url = url
        self.transfers = transfers
        protocol = get_protocol(url)
        try:
            self.fs, self.root = fsspec.url_to_fs(url, skip_instance_cache=True,
                                                  **_options(protocol))
        except ImportError as exc:
            raise RemoteError(f"remote {url!r} needs a package that is not installed ({exc}): "
                              "install it, or use a folder or s3:// URL") from exc
        except ValueError as exc:
            raise RemoteError(f"remote {url!r} is not a URL fsspec can open ({exc}): {FIX}"
                              ) from exc
        self.root = self.root.rstrip("/")
        self.broken: str | None = None  # why restores stopped, after a transport failure
        self.pulled = Transfer()  # what restores brought in so far
        with self._errors("cannot be reached"):
            if self.fs.isfile(self.root):
                raise RemoteError(f"remote {url!r} is a file, not a folder: name a folder or "
                                  "prefix (the first `gloss push` creates it)")
            self.holds_runs = self.fs.exists(f"{self.root}/runs")

    def __str__(self) -> str:
        return self.url

    # --- keys ----------------------------------------------------------------------------
    def _blob(self, digest: str) -> str:
        return f"{self.root}/blobs/{digest[:2]}/{digest}"

    def _manifest(self, key: str) -> str:
        return f"{self.root}/runs/{key[:2]}/{key}.json"

    def _tmp(self, name: str) -> str:
        return f"{self.root}/tmp/{name}.{uuid.uuid4().hex[:12]}"

    @contextmanager
    def _errors(self, what: str) -> Iterator[None]:
        """Turn whatever the fsspec backend raises (OSError, botocore and aiohttp errors, ...)
        into one RemoteError naming the URL and what to check."""
        try:
            yield
        except RemoteError:
            raise
        except Exception as exc:  # backends raise their own types; all mean the same here
            raise RemoteError(f"remote {self.url!r} {what}: {type(exc).__name__}: {exc}; {FIX}"
                              ) from exc

    def _each(self, fn: Callable[[Any], Any], items: list) -> list:
        """fn over items, `transfers` at a time; the results in order. The first error is
        raised once the calls already started have ended (those not started are cancelled)."""
        if self.transfers == 1 or len(items) < 2:
            return [fn(item) for item in items]
        with ThreadPoolExecutor(min(self.transfers, len(items))) as pool:
            futures = [pool.submit(fn, item) for item in items]
            try:
                return [f.result() for f in futures]
            except BaseException:
                for f in futures:
                    f.cancel()
                raise

    # --- push ----------------------------------------------------------------------------
    def push(self, store: Store, keys: Iterable[str]) -> Transfer:
        """Upload the runs `keys` of `store`: each run's blobs that the remote lacks, then its
        manifest (last, so a manifest on the remote means all of its blobs are there). Runs whose
        manifest is already there are skipped. Raises RemoteError when a transfer fails; what was
        uploaded stays, and a second push uploads the rest."""
        report = Transfer()
        with self._errors("push failed (what was uploaded is kept; push again for the rest)"):
            for key in keys:
                manifest = store.read_manifest(key)
                if manifest is None:
                    continue
                if self.fs.exists(self._manifest(key)):
                    report.present += 1
                    continue
                files = {}  # digest -> (path, size): a blob in two outputs is sent once
                for record in manifest["outputs"].values():
                    base = store.output_path(record)
                    for rel, digest, size, *_ in record["files"]:
                        files.setdefault(digest, (base / rel if rel else base, size))
                sent = [size for size in self._each(self._push_blob, list(files.items()))
                        if size is not None]
                report.blobs += len(sent)
                report.bytes += sum(sent)
                text = json.dumps(manifest, sort_keys=True).encode()
                tmp = self._tmp(key)
                self.fs.pipe_file(tmp, text)
                self.fs.mv(tmp, self._manifest(key))
                report.runs += 1
        return report

    def _push_blob(self, item: tuple[str, tuple[Path, int]]) -> int | None:
        """Upload one blob (digest, (local path, size)) unless the remote has it: its size, or
        None when it was there."""
        digest, (path, size) = item
        if self.fs.exists(self._blob(digest)):
            return None
        self._upload(path, self._blob(digest), size)
        return size

    def _upload(self, path: Path, final: str, size: int) -> None:
        """Copy a local file to `final` through a temporary key; a partial upload is removed
        (or, if the process dies, left under tmp/, where nothing reads it)."""
        tmp = self._tmp(Path(final).name)
        try:
            self.fs.put_file(str(path), tmp)
            got = self.fs.size(tmp)
            if got != size:
                raise OSError(f"uploaded {got} of {size} bytes of {path}")
            self.fs.mv(tmp, final)
        except BaseException:
            with suppress(Exception):  # best effort: the upload's own error is the one to report
                self.fs.rm_file(tmp)
            raise

    # --- restore -------------------------------------------------------------------------
    def restore(self, store: Store, key: str) -> dict | None:
        """Bring run `key` into `store` from the remote: its blobs the store lacks (each checked
        against its digest before it is published), its outputs laid out from them, and its
        manifest (written last, with this store's stat fields). Returns the output records, or
        None when the remote does not hold the run or a blob of it could not be had: the run is
        then computed. Problems are collected in `pulled.problems`, not raised; after a
        transport failure the remote is not asked again in this process (`broken`)."""
        if self.broken:
            return None
        manifest = self._read_manifest(key)
        if manifest is None:
            return None
        wanted = dict(_files(manifest))  # digest -> size, each blob once
        results = self._each(lambda d: self._download(store, d),
                             [d for d in wanted if not store.has_blob(d)])
        run = f"{manifest['instance']}@{manifest.get('mesh') or '*'}"
        for got in results:
            if got.why is None:
                self.pulled.blobs += 1
                self.pulled.bytes += got.bytes
            elif got.why == "broken":
                if not self.broken:
                    self._broke(got.error)
            elif got.why == "missing":
                self.pulled.problems.append(f"{run}: blob {got.digest[:16]} is not on "
                                            f"{self.url} (push the run again); the run is "
                                            "computed")
            else:
                self.pulled.problems.append(
                    f"{run}: blob {got.digest[:16]} from {self.url} failed verification "
                    f"({got.bytes} of {wanted[got.digest]} bytes, content does not match its "
                    "digest); discarded, the run is computed")
        if any(got.why is not None for got in results):
            return None
        outputs = {name: store.link_output(record)
                   for name, record in manifest["outputs"].items()}
        manifest["outputs"] = outputs
        manifest["restored_from"] = self.url
        store.write_manifest(manifest)
        for record in outputs.values():
            store.record_producer(record["digest"], key)
        self.pulled.runs += 1
        return outputs

    def _read_manifest(self, key: str) -> dict | None:
        try:
            return json.loads(self.fs.cat_file(self._manifest(key)))
        except FileNotFoundError:
            return None
        except ValueError:  # not written by a push (they are whole): ignore it, recompute
            self.pulled.problems.append(f"manifest of run {key[:16]} on {self.url} is not JSON; "
                                        "ignored (the run is computed)")
            return None
        except Exception as exc:  # see _errors: any backend error means the remote is gone
            self._broke(f"{type(exc).__name__}: {exc}")
            return None

    def _download(self, store: Store, digest: str) -> Fetched:
        """Fetch blob `digest` into the store's tmp/ and publish it once its digest checks out
        (one of `restore`'s transfers, on its threads: it reports, `restore` records)."""
        tmp = store.root / "tmp" / f"remote-{digest}.{uuid.uuid4().hex[:8]}"
        tmp.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.fs.get_file(self._blob(digest), str(tmp))
        except FileNotFoundError:
            tmp.unlink(missing_ok=True)
            return Fetched(digest, 0, "missing")
        except Exception as exc:  # see _errors
            tmp.unlink(missing_ok=True)
            return Fetched(digest, 0, "broken", f"{type(exc).__name__}: {exc}")
        got = tmp.stat().st_size
        return Fetched(digest, got, None if store.add_blob(tmp, digest) else "bad")

    def _broke(self, error: str) -> None:
        self.broken = error
        self.pulled.problems.append(f"remote {self.url!r} failed ({error}); the rest of this "
                                    f"command goes on without it; {FIX}")
