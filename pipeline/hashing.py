"""Content digests: files, directory trees, canonical JSON, and the code fingerprint of a stage.

Every digest is blake3, hex-encoded (64 characters).
"""

from __future__ import annotations

import ast
import json
import os
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import blake3

CHUNK = 1 << 20
# A file modified less than this many seconds ago is rehashed every time: coarse timestamps on
# network filesystems could otherwise hide a second write within the same tick.
FRESH_SECONDS = 3.0


def digest_bytes(data: bytes) -> str:
    return blake3.blake3(data).hexdigest()


# One encoder for every call: json.dumps with these options would build a new one each time
# (the text is the same; this is only cheaper when keying thousands of runs).
_CANONICAL = json.JSONEncoder(sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                              allow_nan=False)


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: equal values give equal text."""
    return _CANONICAL.encode(value)


def digest_json(value: Any) -> str:
    return digest_bytes(canonical_json(value).encode())


def digest_file(path: Path) -> str:
    h = blake3.blake3()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            h.update(chunk)
    return h.hexdigest()


def tree_digest(entries: list[tuple[str, str]]) -> str:
    """Digest of a directory from its sorted (relative posix path, file digest) entries."""
    return digest_json({"tree": sorted(entries)})


class StatCache:
    """Remembers file digests by (inode, size, mtime_ns) so unchanged files are not rehashed.

    The cache is a JSON file; losing it only costs rehashing. Files modified within the last
    FRESH_SECONDS are never cached.
    """

    def __init__(self, path: Path):
        self.path = path
        self._entries: dict[str, list] | None = None
        self._dirty = False

    def _load(self) -> dict[str, list]:
        if self._entries is None:
            try:
                self._entries = json.loads(self.path.read_text())
            except (OSError, ValueError):
                self._entries = {}
        return self._entries

    def digest(self, path: Path) -> str:
        key = os.path.abspath(path)
        st = os.stat(key)
        if stat.S_ISDIR(st.st_mode):
            return self.digest_dir(Path(key))
        sig = [st.st_ino, st.st_size, st.st_mtime_ns]
        entries = self._load()
        hit = entries.get(key)
        if hit is not None and hit[:3] == sig:
            return hit[3]
        value = digest_file(Path(key))
        if time.time() - st.st_mtime_ns / 1e9 > FRESH_SECONDS:
            entries[key] = [*sig, value]
        else:
            entries.pop(key, None)
        self._dirty = True
        return value

    def digest_dir(self, root: Path) -> str:
        entries = []
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames.sort()
            for name in sorted(filenames):
                p = Path(dirpath) / name
                entries.append((p.relative_to(root).as_posix(), self.digest(p)))
        return tree_digest(entries)

    def save(self) -> None:
        if not self._dirty or self._entries is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(self._entries))
        os.replace(tmp, self.path)
        self._dirty = False


# --- code fingerprints ------------------------------------------------------------------------


@dataclass(frozen=True)
class CodeFingerprint:
    """The digest of a stage's code: its module and every project module it imports.

    modules maps a path relative to the project root to the digest of that module's AST;
    folders are the project folders (relative paths, "." for the root) whose listing decided
    where an import comes from: a module file added there could change the fingerprint.
    """

    digest: str
    modules: dict[str, str]
    folders: tuple[str, ...] = ()


_ast_cache: dict[str, tuple[tuple[int, int], str, list[str]]] = {}


def _strip_docstrings(tree: ast.AST) -> None:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]


def _module_info(path: Path, module: str, is_package: bool) -> tuple[str, list[str]]:
    """(AST digest, imported module names) of one source file, cached by (mtime, size)."""
    st = path.stat()
    sig = (st.st_mtime_ns, st.st_size)
    cached = _ast_cache.get(str(path))
    if cached and cached[0] == sig:
        return cached[1], cached[2]
    tree = ast.parse(path.read_text(), filename=str(path))
    imports: list[str] = []
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imports.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1])
                target = f"{base}.{node.module}" if node.module else base
            else:
                target = node.module or ""
            imports.append(target)
            imports.extend(f"{target}.{alias.name}" for alias in node.names)
    _strip_docstrings(tree)
    value = digest_bytes(ast.dump(tree, include_attributes=False).encode())
    _ast_cache[str(path)] = (sig, value, imports)
    return value, imports


def module_name(relpath: str) -> str:
    """The dotted name of the module at `relpath` (a path of CodeFingerprint.modules)."""
    name = relpath.removesuffix(".py").replace("/", ".")
    return name.removesuffix(".__init__")


def _find_source(root: Path, module: str) -> tuple[Path, bool] | None:
    base = root.joinpath(*module.split("."))
    if (base / "__init__.py").is_file():
        return base / "__init__.py", True
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py"), False
    return None


def code_fingerprint(module: str, root: Path, exclude: tuple[str, ...] = ("pipeline",)
                     ) -> CodeFingerprint:
    """Fingerprint `module` (dotted name) and the project modules it imports, transitively.

    Project modules are those whose source lies under `root`; the engine's own package is
    excluded (its behaviour is covered by the engine schema version). Formatting, comments and
    docstrings do not change the fingerprint; any other code change does. Imports inside
    functions count too.
    """
    seen: dict[str, str] = {}
    folders: set[Path] = set()
    todo = [module]
    visited: set[str] = set()
    while todo:
        name = todo.pop()
        if name in visited or not name or name.split(".")[0] in exclude:
            continue
        visited.add(name)
        parts = name.split(".")
        # Importing a.b.c runs a/__init__.py and a/b/__init__.py too.
        todo.extend(".".join(parts[:i]) for i in range(1, len(parts)))
        folders.update(_deciding_folders(root, root.joinpath(*parts)))
        found = _find_source(root, name)
        if found is None:
            continue
        path, is_package = found
        value, imports = _module_info(path, name, is_package)
        seen[path.relative_to(root).as_posix()] = value
        todo.extend(imports)
    return CodeFingerprint(digest_json(sorted(seen.items())), dict(sorted(seen.items())),
                           tuple(sorted(f.relative_to(root).as_posix() for f in folders)))


def _deciding_folders(root: Path, base: Path) -> list[Path]:
    """The folders whose listing decides whether `base`.py or `base`/__init__.py exists: base's
    parent (or, where it is missing, its nearest existing ancestor up to root) and base itself
    when it is a folder."""
    if base.is_dir():
        return [base, base.parent]
    folder = base.parent
    while folder != root and not folder.is_dir():
        folder = folder.parent
    return [folder]
