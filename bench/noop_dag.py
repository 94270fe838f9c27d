"""The synthetic DAG of the engine benchmarks: 9 chained trivial stages over N mesh files."""

from __future__ import annotations

from pathlib import Path


def write_noop_dag(root: Path, meshes: int, stages: int = 9, p5: int = 0) -> Path:
    """Write N small 'mesh' files and a DAG chaining `stages` trivial stages; return its path."""
    mesh_dir = root / "meshes"
    mesh_dir.mkdir(parents=True, exist_ok=True)
    for i in range(meshes):
        f = mesh_dir / f"m{i:05d}.obj"
        if not f.exists():
            f.write_text(f"v {i} 0 0\n")
    lines = ["name: noop", "stages_package: bench.noop_stages", "keep_going: true",
             "meshes:", "  - glob: 'meshes/*.obj'", "stages:", "  s1: {stage: first}"]
    for s in range(2, stages + 1):
        p = p5 if s == 5 else 0
        wire = f"inputs: {{data: s{s - 1}.out}}"
        lines.append(f"  s{s}: {{stage: chain, {wire}, params: {{p: {p}}}}}")
    path = root / "noop.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path
