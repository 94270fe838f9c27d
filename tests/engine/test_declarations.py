"""The declaration cache (pipeline/declarations.py): a no-op re-run imports no stage module, no
pydantic and no PyYAML, and every edit after one is still seen, re-running exactly what it
affects."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

import pytest

from pipeline.hashing import digest_bytes

PROBE = ("import sys; from pipeline.cli import main; code = main(sys.argv[1:]); "
         "print('imported', sorted(m for m in sys.modules "
         "if m.split('.')[0] in ('pydantic', 'yaml', 'declpkg'))); sys.exit(code)")

SOURCE = '''
"""The mesh file's text with a tag."""
from pydantic import Field

from pipeline import Context, MeshSource, Params, stage


class SourceParams(Params):
    tag: str = Field("s", description="appended to the text")


@stage(inputs={"src": MeshSource()}, outputs={"data": "data.txt"}, params=SourceParams)
def source(ctx: Context[SourceParams]) -> None:
    ctx.outputs["data"].write_text(ctx.inputs["src"].read_text() + ctx.params.tag)
'''

SCALED = '''
"""The upstream text, repeated."""
from pydantic import Field

from declpkg import helper
from pipeline import Context, Params, stage


class ScaledParams(Params):
    factor: int = Field(2, ge=1, description="repetitions, before the helper's scale")


@stage(inputs={"data": "source.data"}, outputs={"data": "data.txt"}, params=ScaledParams)
def scaled(ctx: Context[ScaledParams]) -> None:
    text = ctx.inputs["data"].read_text()
    ctx.outputs["data"].write_text(text * helper.scale(ctx.params.factor))


def _unused():
    from declpkg import extra  # absent at first: the code fingerprint looks for it all the same
'''

DAG = """
name: d
stages_package: declpkg
meshes:
  - {id: a, path: a.txt}
  - {id: b, path: b.txt}
stages:
  source: {}
  scaled: {}
"""


@pytest.fixture
def denv(env):
    """`env` with the package declpkg beside the DAG, its files and folders settled (older than
    FRESH_SECONDS, so the cache keeps their entries)."""
    pkg = env.root / "declpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("def scale(x):\n    return x\n")
    (pkg / "source.py").write_text(SOURCE)
    (pkg / "scaled.py").write_text(SCALED)
    env.write(DAG)
    env.store.root.mkdir(parents=True)
    (env.root / "slots").mkdir(exist_ok=True)  # the runs' slot table ($GLOSS_SLOT_DIR), made now
    settle(env)
    yield env
    for name in [m for m in sys.modules if m.split(".")[0] == "declpkg"]:
        del sys.modules[name]


def settle(env) -> None:
    """Date the package's files and folders (and the folder holding it) a minute back, later
    than the last settle: what a cached entry records changes with each settle after an edit."""
    past = time.time() - 60
    for path in [*sorted((env.root / "declpkg").rglob("*")), env.root / "declpkg", env.root]:
        os.utime(path, (past, past))


def run(env) -> tuple[set[str], list[str]]:
    """`gloss run` in a fresh process: (the runs it executed, the declpkg, pydantic and yaml
    modules its driver imported)."""
    argv, full_env = env.command("run", "dag.yaml", "--executor", "inline", "-q")
    argv[1:3] = ["-c", PROBE]  # python -m pipeline.cli run ... -> python -c PROBE run ...
    start = time.time()
    proc = subprocess.run(argv, capture_output=True, text=True, env=full_env, cwd=env.root)
    assert proc.returncode == 0, (proc.stdout, proc.stderr)
    imported = json.loads(re.search(r"^imported (.*)$", proc.stdout, re.M).group(1)
                          .replace("'", '"'))
    ran = {run for run, entry in env.store.read_dag_state("d")["nodes"].items()
           if env.store.read_manifest(entry["key"])["timings"]["started"] >= start}
    return ran, imported


def edit(env, name: str, text: str) -> None:
    (env.root / "declpkg" / name).write_text(text)
    settle(env)


def test_a_no_op_rerun_imports_no_stage_module_and_no_pydantic(denv):
    denv.write(DAG, **{"a.txt": "alpha", "b.txt": "beta"})
    ran, imported = run(denv)
    assert ran == {"source@a", "source@b", "scaled@a", "scaled@b"}
    assert {"pydantic", "yaml", "declpkg.source", "declpkg.scaled"} <= set(imported)
    assert run(denv) == (set(), [])
    modules = json.loads(denv.store.declarations_path.read_text().partition("\n")[2])["modules"]
    assert set(modules) == {"declpkg.source", "declpkg.scaled"}
    assert set(modules["declpkg.scaled"]["files"]) == {"declpkg/__init__.py", "declpkg/helper.py",
                                                       "declpkg/scaled.py"}


def test_edits_after_a_cached_no_op_rerun_exactly_what_they_affect(denv):
    denv.write(DAG, **{"a.txt": "alpha", "b.txt": "beta"})
    run(denv)
    assert run(denv) == (set(), [])
    out = denv.root / "store" / "views" / "d"

    edit(denv, "helper.py", "def scale(x):\n    return x * 3\n")  # a module the stage imports
    assert run(denv)[0] == {"scaled@a", "scaled@b"}
    assert (out / "b" / "scaled" / "data.txt").read_text() == "betas" * 6

    edit(denv, "scaled.py", SCALED.replace("Field(2,", "Field(3,"))  # a parameter's default
    assert run(denv)[0] == {"scaled@a", "scaled@b"}
    assert (out / "b" / "scaled" / "data.txt").read_text() == "betas" * 9
    assert run(denv) == (set(), [])

    denv.write(DAG.replace("{id: b, path: b.txt}", "{id: b, path: b.txt, params: {scaled: "
                           "{factor: 1}}}"))  # a per-mesh parameter in the DAG
    ran, imported = run(denv)
    assert ran == {"scaled@b"} and "declpkg.scaled" in imported
    assert (out / "b" / "scaled" / "data.txt").read_text() == "betas" * 3
    denv.write(DAG)  # back: the runs are in the store, the parameters in the cache
    assert run(denv) == (set(), [])
    assert (out / "b" / "scaled" / "data.txt").read_text() == "betas" * 9

    (denv.root / "a.txt").write_text("alpha2")  # an input file
    assert run(denv)[0] == {"source@a", "scaled@a"}

    edit(denv, "extra.py", "X = 1\n")  # a module the stage names appears in its package
    assert run(denv)[0] == {"scaled@a", "scaled@b"}

    output = denv.store.output_path(denv.store.read_dag_state("d")["nodes"]["source@b"]
                                    ["outputs"]["data"])
    output.unlink()  # a missing output: recomputed, byte-identical, so nothing downstream
    assert run(denv)[0] == {"source@b"}
    assert run(denv) == (set(), [])


def _sealed(data: dict) -> str:
    """A cache file's text: the digest of the body, then the body."""
    body = json.dumps(data)
    return f"{digest_bytes(body.encode())}\n{body}"


@pytest.mark.parametrize("damage", ["garbage", "flipped", "wrong_shape", "bad_entries"])
def test_a_corrupted_cache_is_ignored(denv, damage):
    denv.write(DAG, **{"a.txt": "alpha", "b.txt": "beta"})
    run(denv)
    path = denv.store.declarations_path
    data = json.loads(path.read_text().partition("\n")[2])
    if damage == "garbage":
        path.write_bytes(b"\x00{not json")
    elif damage == "flipped":  # valid JSON that no longer matches its digest
        assert '"factor": 2' in path.read_text()
        path.write_text(path.read_text().replace('"factor": 2', '"factor": 3'))
    elif damage == "wrong_shape":
        path.write_text(_sealed({"env": data["env"], "modules": ["declpkg.source"], "dags": {}}))
    else:
        data["modules"]["declpkg.source"]["stage"]["resources"] = "many"
        data["modules"]["declpkg.scaled"]["files"] = None
        data["dags"] = {key: "{not json" for key in data["dags"]}
        path.write_text(_sealed(data))
    ran, imported = run(denv)
    assert ran == set() and {"declpkg.source", "declpkg.scaled"} <= set(imported)
    assert run(denv) == (set(), [])  # rewritten whole


def test_bad_parameters_of_a_cached_stage_are_reported_as_before(denv):
    denv.write(DAG, **{"a.txt": "alpha", "b.txt": "beta"})
    run(denv)
    for params, message in [
        ("{factor: 0}", "dag.yaml:9: stages.scaled.params.factor: Input should be greater than "
                        "or equal to 1 (got 0)"),
        ("{factr: 2}", "dag.yaml:9: stages.scaled.params.factr: unknown parameter of stage "
                       "'scaled'; did you mean 'factor'? parameters: factor"),
    ]:
        denv.write(DAG.replace("scaled: {}", f"scaled: {{params: {params}}}"))
        proc = denv.gloss("run", "dag.yaml")
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
