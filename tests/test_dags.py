"""Every DAG file the project ships loads, and the README's table of DAG files lists each one."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.dag import load_dag

REPO = Path(__file__).resolve().parents[1]
DAGS = sorted((REPO / "dags").glob("*.yaml"))


@pytest.mark.parametrize("path", DAGS, ids=[p.name for p in DAGS])
def test_a_shipped_dag_loads_and_the_readme_lists_it(path: Path):
    dag = load_dag(path)
    assert dag.name == path.stem
    assert f"| `dags/{path.name}` |" in (REPO / "README.md").read_text()


def test_the_seeds_dag_replicates_the_benchmark_with_seed_0_as_its_own_run():
    seeds, benchmark = load_dag(REPO / "dags" / "seeds.yaml"), load_dag(REPO / "dags" /
                                                                     "benchmark.yaml")
    assert seeds.seed == benchmark.seed
    assert seeds.mesh_ids == benchmark.instance_meshes("train_per_patch") == ["urchin", "cylinder"]
    for mesh in seeds.mesh_ids:
        assert seeds.mesh(mesh).generate == benchmark.mesh(mesh).generate
        for ours, theirs in [("build_patches", "build_patches"), ("train_s0", "train"),
                             ("train_pp_s0", "train_per_patch")]:
            assert seeds.params_json(ours, mesh) == benchmark.params_json(theirs, mesh)
    assert [seeds.seed_of(f"train_s{r}") for r in range(4)] == [0, 1, 2, 3]
    assert seeds.seed_of("evaluate_s3") == benchmark.seed  # the same evaluation cameras
