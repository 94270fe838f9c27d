"""Locks across processes and stale-lock breaking; the stat cache; code fingerprints."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import hashing
from pipeline.hashing import StatCache, code_fingerprint, digest_file
from pipeline.locks import FileLock, LockTimeout


def test_lock_excludes_and_times_out(tmp_path):
    a = FileLock(tmp_path / "k.lock")
    a.acquire()
    with pytest.raises(LockTimeout):
        FileLock(tmp_path / "k.lock", timeout=0.2).acquire()
    a.release()
    with FileLock(tmp_path / "k.lock", timeout=1):
        assert (tmp_path / "k.lock").exists()
    assert not (tmp_path / "k.lock").exists()


def test_lock_of_dead_process_is_broken(tmp_path):
    path = tmp_path / "k.lock"
    repo = str(Path(__file__).parents[2])
    code = (f"import os, sys; sys.path.insert(0, {repo!r}); from pipeline.locks import FileLock; "
            f"FileLock({str(path)!r}).try_acquire(); os._exit(0)")
    subprocess.run([sys.executable, "-c", code], check=True)
    assert path.exists()
    with FileLock(path, timeout=5):
        owner = json.loads(path.read_text())
        assert owner["pid"] == os.getpid()


def test_lock_from_other_host_is_stale_only_after_heartbeat_timeout(tmp_path, monkeypatch):
    path = tmp_path / "k.lock"
    path.write_text(json.dumps({"host": "elsewhere", "pid": 1, "start": "", "token": "x"}))
    lock = FileLock(path, timeout=0.3)
    with pytest.raises(LockTimeout):
        lock.acquire()  # fresh heartbeat: respected
    old = time.time() - 120
    os.utime(path, (old, old))
    lock.acquire()  # heartbeat 2 minutes old: broken
    lock.release()


def test_stat_cache_skips_rehash_but_not_for_fresh_files(tmp_path, monkeypatch):
    f = tmp_path / "big.bin"
    f.write_bytes(b"x" * 1000)
    old = time.time() - 100
    os.utime(f, (old, old))
    cache = StatCache(tmp_path / "stat.json")
    calls = []
    real = hashing.digest_file
    monkeypatch.setattr(hashing, "digest_file", lambda p: calls.append(p) or real(p))
    d = cache.digest(f)
    cache.save()
    again = StatCache(tmp_path / "stat.json")
    assert again.digest(f) == d and len(calls) == 1  # cached across processes
    f.write_bytes(b"y" * 1000)  # same size, fresh mtime
    assert again.digest(f) == digest_file(f) != d
    assert again.digest(f) == digest_file(f)
    assert len(calls) == 3  # a file modified seconds ago is rehashed every time


def test_fingerprint_ignores_comments_docstrings_and_formatting(tmp_path):
    pkg = tmp_path / "fp"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "util.py").write_text("X = 1\n")
    (pkg / "m.py").write_text('"""doc"""\nfrom fp import util\n\ndef f():\n    return util.X\n')
    a = code_fingerprint("fp.m", tmp_path)
    assert set(a.modules) == {"fp/__init__.py", "fp/util.py", "fp/m.py"}
    (pkg / "m.py").write_text('"""other doc"""\n# c\nfrom fp import util\ndef f( ):\n'
                              '    """doc"""\n    return util.X  # x\n')
    assert code_fingerprint("fp.m", tmp_path).digest == a.digest
    (pkg / "m.py").write_text('from fp import util\ndef f():\n    return util.X + 1\n')
    assert code_fingerprint("fp.m", tmp_path).digest != a.digest


def test_fingerprint_follows_relative_and_function_level_imports(tmp_path):
    pkg = tmp_path / "fq"
    (pkg / "sub").mkdir(parents=True)
    for p in (pkg / "__init__.py", pkg / "sub" / "__init__.py"):
        p.write_text("")
    (pkg / "sub" / "deep.py").write_text("Y = 2\n")
    (pkg / "sub" / "m.py").write_text("def f():\n    from .deep import Y\n    import numpy\n"
                                      "    return Y\n")
    fp = code_fingerprint("fq.sub.m", tmp_path)
    assert "fq/sub/deep.py" in fp.modules
    assert not any("numpy" in m for m in fp.modules)
    before = fp.digest
    (pkg / "sub" / "deep.py").write_text("Y = 3\n")
    assert code_fingerprint("fq.sub.m", tmp_path).digest != before
