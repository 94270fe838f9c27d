"""Meshes uploaded to `gloss serve`: stored in the store, content-addressed, and checked by
parsing them in a child process with time and memory limits before any session uses them.

    <store>/uploads/<digest>/<name>        the bytes as sent (digest: blake3, 32 hex digits)
    <store>/uploads/<digest>/upload.json   {"name", "faces", "vertices", "uv", "bytes"}, once
                                           the check passed

A session of an upload gets the mesh id `upload-<first 12 digits>`; its runs treat the file as
one more mesh of the DAG (`python -m stages.apps.uploads FILE` is the check the server runs).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from blake3 import blake3

from pipeline.store import atomic_write
from stages.io.atomic import atomic_path

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}\.(obj|ply|stl|off|glb)$", re.IGNORECASE)
DIGEST_RE = re.compile(r"^[0-9a-f]{32}$")
CHECK_SECONDS = 60.0  # wall time of the parse
CHECK_MEMORY = 4 * 2**30  # address space of the parsing process, bytes


class UploadError(ValueError):
    """An upload refused: the message says why and what to send instead."""


@dataclass(frozen=True)
class Upload:
    digest: str
    name: str
    path: Path  # the stored file
    faces: int
    vertices: int
    uv: bool

    @property
    def mesh_id(self) -> str:
        return mesh_id(self.digest)

    def summary(self) -> dict:
        return {"upload": self.digest, "name": self.name, "mesh": self.mesh_id,
                "faces": self.faces, "vertices": self.vertices, "uv": self.uv}


def mesh_id(digest: str) -> str:
    return f"upload-{digest[:12]}"


def store_upload(root: Path, name: str, data: bytes, *, seconds: float = CHECK_SECONDS,
                 memory: int = CHECK_MEMORY) -> Upload:
    """Store `data` as `name` under `root` (the store's uploads folder) and check it; the same
    bytes again return the stored upload. UploadError (and nothing left behind) when the name
    is not allowed or the file does not parse as a mesh within the limits."""
    if not NAME_RE.match(name):
        raise UploadError(f"name {name[:60]!r} refused: give a plain file name (letters, digits, "
                          "'_', '-', '.') ending in .obj, .ply, .stl, .off or .glb")
    if not data:
        raise UploadError("the upload is empty: send the mesh file's bytes as the body")
    digest = blake3(data).hexdigest()[:32]
    folder = root / digest
    if (folder / "upload.json").is_file():
        return read_upload(root, digest)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    try:
        with atomic_path(path) as tmp:
            tmp.write_bytes(data)
        info = check_mesh(path, seconds=seconds, memory=memory)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    atomic_write(folder / "upload.json", json.dumps({"name": name, "bytes": len(data), **info}))
    return read_upload(root, digest)


def read_upload(root: Path, digest: str) -> Upload:
    """A checked upload; KeyError when there is none of that digest."""
    if not DIGEST_RE.match(digest) or not (root / digest / "upload.json").is_file():
        raise KeyError(digest)
    info = json.loads((root / digest / "upload.json").read_text())
    return Upload(digest, info["name"], root / digest / info["name"], int(info["faces"]),
                  int(info["vertices"]), bool(info["uv"]))


def check_mesh(path: Path, *, seconds: float = CHECK_SECONDS,
               memory: int = CHECK_MEMORY) -> dict:
    """Parse the mesh file in a child process limited to `seconds` and `memory` bytes of address
    space; returns {"faces", "vertices", "uv"}; UploadError with the parser's message."""

    def limit() -> None:  # in the child, before it starts
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
        cpu = max(1, int(seconds))
        resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu))

    try:
        done = subprocess.run([sys.executable, "-m", "stages.apps.uploads", str(path)],
                              capture_output=True, text=True, timeout=seconds, preexec_fn=limit,
                              cwd=Path(__file__).resolve().parents[2])
    except subprocess.TimeoutExpired:
        raise UploadError(f"{path.name} was not parsed within {seconds:g} s: send a smaller "
                          "mesh") from None
    if done.returncode != 0:
        lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
        reason = lines[-1] if lines else f"the parser was stopped (exit {done.returncode})"
        reason = reason.replace(str(path), path.name)  # no path of the server's machine
        if done.returncode < 0 or "MemoryError" in reason:
            reason = (f"the parser ran out of its limits ({memory / 2**30:g} GiB, {seconds:g} "
                      "s): send a smaller mesh")
        raise UploadError(f"{path.name} is not a mesh this server can use: {reason}")
    return json.loads(done.stdout)


def _main(argv: list[str]) -> int:
    """The check: parse the file as `prepare_mesh` does and print its counts as JSON."""
    from stages.io.mesh_files import load_mesh_file

    try:
        source = load_mesh_file(argv[0])
        faces = sum(len(p.faces) for p in source.parts)
        vertices = sum(len(p.vertices) for p in source.parts)
        if faces == 0:
            raise ValueError("it has no faces")
    except Exception as exc:  # the message is the server's reply
        print(f"{exc}", file=sys.stderr)
        return 2
    uv = all(p.uv is not None for p in source.parts)
    print(json.dumps({"faces": int(faces), "vertices": int(vertices), "uv": uv}))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
