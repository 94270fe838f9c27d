"""Why a run will happen: the difference between a run's key fields now and at its last run."""

from __future__ import annotations

from typing import Any

from .hashing import canonical_json


def _short(value: Any) -> str:
    text = canonical_json(value) if not isinstance(value, str) else value
    return text if len(text) <= 40 else text[:37] + "..."


def diff_fields(old: dict, new: dict, old_modules: dict | None = None,
                new_modules: dict | None = None) -> list[str]:
    """Field-by-field changes, e.g. ['params.count: 16 -> 32', 'code: stages/x.py changed',
    'input cameras changed']."""
    changes: list[str] = []
    if old.get("schema") != new.get("schema"):
        changes.append(f"engine schema: {old.get('schema')} -> {new.get('schema')}")
    if old.get("stage") != new.get("stage"):
        changes.append(f"stage: {old.get('stage')} -> {new.get('stage')}")
    if old.get("version") != new.get("version"):
        changes.append(f"version: {old.get('version')!r} -> {new.get('version')!r}")
    if old.get("code") != new.get("code"):
        om, nm = old_modules or {}, new_modules or {}
        files = sorted(set(om) | set(nm))
        parts = []
        for f in files:
            if f not in om:
                parts.append(f"{f} added")
            elif f not in nm:
                parts.append(f"{f} no longer imported")
            elif om[f] != nm[f]:
                parts.append(f"{f} changed")
        changes.append("code: " + (", ".join(parts) or "changed"))
    op, np_ = old.get("params", {}), new.get("params", {})
    for name in sorted(set(op) | set(np_)):
        if op.get(name) != np_.get(name):
            changes.append(f"params.{name}: {_short(op.get(name))} -> {_short(np_.get(name))}")
    oi, ni = old.get("inputs", {}), new.get("inputs", {})
    for name in sorted(set(oi) | set(ni)):
        if oi.get(name) != ni.get(name):
            a, b = oi.get(name), ni.get(name)
            if isinstance(a, dict) and isinstance(b, dict):
                meshes = sorted(m for m in set(a) | set(b) if a.get(m) != b.get(m))
                changes.append(f"input {name} changed for {len(meshes)} mesh(es): "
                               + ", ".join(meshes[:5]) + (" ..." if len(meshes) > 5 else ""))
            else:
                changes.append(f"input {name} changed")
    if old.get("seed") != new.get("seed"):
        changes.append(f"seed: {old.get('seed')} -> {new.get('seed')}")
    return changes
