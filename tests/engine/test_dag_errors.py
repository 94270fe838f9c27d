"""Every bad-DAG error is one clear line naming file, line, key and fix (test 8)."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.dag import DagError, load_dag

HEAD = """name: t
stages_package: tests.engine.stages
meshes:
  - {id: a, path: a.txt}
"""


def _err(env, text: str) -> str:
    env.write(text)
    with pytest.raises(DagError) as info:
        load_dag(env.dag_path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(str(env.dag_path))
    return message


def test_unknown_stage_suggests_close_match(env):
    msg = _err(env, HEAD + "stages:\n  source: {}\n  dubble: {}\n")
    assert f"{env.dag_path}:7: stages.dubble: no stage module tests.engine.stages.dubble" in msg
    assert "did you mean 'double'?" in msg


def test_unknown_parameter_suggests_close_match(env):
    msg = _err(env, HEAD + "stages:\n  source: {}\n  double: {params: {factr: 3}}\n")
    assert ":7: stages.double.params.factr: unknown parameter of stage 'double'" in msg
    assert "did you mean 'factor'?" in msg and "parameters: factor" in msg


def test_bad_parameter_value(env):
    msg = _err(env, HEAD + "stages:\n  source: {}\n  double:\n    params:\n      factor: 0\n")
    assert ":9: stages.double.params.factor: Input should be greater than or equal to 1" in msg
    assert "(got 0)" in msg


def test_cycle(env):
    msg = _err(env, HEAD + "stages:\n  source: {}\n"
               "  double: {inputs: {data: triple.data}}\n"
               "  triple: {stage: double, inputs: {data: double.data}}\n")
    # the error points at the rewired input that closes the cycle, not at `stages:`
    assert msg.startswith(f"{env.dag_path}:7: stages.double.inputs.data: this input closes a "
                          "cycle of stages: ") or msg.startswith(
        f"{env.dag_path}:8: stages.triple.inputs.data: this input closes a cycle of stages: ")
    assert "double -> triple -> double" in msg or "triple -> double -> triple" in msg
    assert msg.endswith("(each feeds the next); wire it to another instance's output")


def test_missing_input_producer(env):
    msg = _err(env, HEAD + "stages:\n  double: {}\n")
    assert ("stages.double: input 'data' of stage 'double' needs source.data, but the DAG has "
            "no stage instance 'source'; add a 'source' entry") in msg


def test_missing_output_of_producer(env):
    msg = _err(env, HEAD + "stages:\n  source: {}\n  double: {inputs: {data: source.dta}}\n")
    assert "stages.double.inputs.data: stage 'source' has no output 'dta'" in msg
    assert "did you mean 'data'?" in msg


def test_missing_mesh_file(env):
    msg = _err(env, "name: t\nstages_package: tests.engine.stages\nmeshes:\n"
               "  - {id: a, path: nothere.obj}\nstages:\n  source: {}\n")
    assert ":4: meshes[0].path: mesh file not found:" in msg
    assert "relative to the DAG file" in msg


def test_glob_without_matches_and_duplicate_ids(env):
    msg = _err(env, "name: t\nstages_package: tests.engine.stages\nmeshes:\n"
               "  - glob: 'none/*.obj'\nstages:\n  source: {}\n")
    assert "meshes[0].glob: pattern" in msg and "matched no files" in msg
    msg = _err(env, HEAD + "  - {id: a, path: b.txt}\nstages:\n  source: {}\n")
    assert "duplicate mesh id 'a'" in msg


def test_yaml_syntax_and_structure(env):
    msg = _err(env, "name: t\nmeshes: [\nstages: {}\n")
    assert "not valid YAML" in msg
    msg = _err(env, "name: t\nmeshes: [a.txt]\n")
    assert "missing required key 'stages'" in msg
    msg = _err(env, HEAD + "stages:\n  source: {}\nstagse: {}\n")
    assert "stagse: unknown key in a DAG file; did you mean 'stages'?" in msg


def test_unknown_input_name_and_entry_key(env):
    msg = _err(env, HEAD + "stages:\n  source: {}\n  double: {inputs: {dat: source.data}}\n")
    assert "stage 'double' has no input 'dat'; did you mean 'data'?" in msg
    msg = _err(env, HEAD + "stages:\n  source: {}\n  double: {param: {factor: 2}}\n")
    assert "stages.double.param: unknown key in stage entry 'double'; did you mean 'params'?" \
        in msg


def test_per_mesh_override_of_unknown_instance(env):
    msg = _err(env, "name: t\nstages_package: tests.engine.stages\nmeshes:\n"
               "  - {id: a, path: a.txt, params: {doubel: {factor: 2}}}\n"
               "stages:\n  source: {}\n  double: {}\n")
    assert "meshes[0].params.doubel: no stage instance 'doubel' in this DAG; did you mean " \
           "'double'?" in msg


def test_cli_prints_error_line_and_exits_2(env):
    env.write(HEAD + "stages:\n  source: {}\n  dubble: {}\n")
    proc = env.gloss("run", "dag.yaml")
    assert proc.returncode == 2
    assert proc.stderr.startswith("gloss: error: ")
    assert "did you mean 'double'?" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("jobs", ["0", "-3", "two"])
def test_a_bad_jobs_count_is_refused_with_the_fix(env, jobs):
    proc = env.gloss("run", "dag.yaml", "--jobs", jobs)
    assert proc.returncode == 2
    assert f"argument --jobs/-j: '{jobs}' is not a number of CPU slots: give a whole number of " \
           "at least 1, or leave --jobs out to use every CPU" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_store_that_is_a_file_is_refused_and_left_as_it_was(env):
    store = env.root / "not_a_store.txt"
    store.write_text("keep me")
    proc = env.gloss("run", "dag.yaml", store=store)
    assert proc.returncode == 2
    assert proc.stderr.strip() == (f"gloss: error: --store {store} is a file, not a store "
                                   "folder: name a folder (it is created if missing) with "
                                   "--store or $GLOSS_STORE")
    assert store.read_text() == "keep me"
    assert env.gloss("status", "dag.yaml", store=store).returncode == 2


def _unwritable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        (path / ".probe").touch()
    except OSError:
        return True
    (path / ".probe").unlink()
    return False


@pytest.mark.parametrize("folder", ["/sys/kernel/gloss-store", "/sys/kernel"])
def test_an_unwritable_store_fails_before_any_stage(env, folder):
    # chmod does not stop root, so the test uses sysfs, which nobody may write.
    if not _unwritable(Path(folder)):
        pytest.skip(f"{folder} is writable here")
    proc = env.gloss("run", "dag.yaml", store=Path(folder))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith(f"gloss: error: --store {folder} cannot be written (")
    assert proc.stderr.strip().endswith("give a folder you can write with --store or "
                                        "$GLOSS_STORE, or fix its permissions")
    assert "ran=" not in proc.stdout


def test_a_stage_typo_lists_only_real_stages(env):
    msg = _err(env, "name: t\nmeshes:\n  - {id: a, path: a.txt}\nstages:\n  trian: {}\n")
    assert "did you mean 'train'?" in msg
    listed = msg.split("available stages: ")[1].split(", ")
    assert {"train", "complete", "evaluate", "export", "prepare_mesh"} <= set(listed)
    assert not {"apps", "geometry", "io", "model", "figures"} & set(listed)  # not stages


@pytest.mark.parametrize("seed", ["'one'", "1.5", "true"])
def test_an_instance_seed_that_is_not_an_integer_is_named(env, seed):
    msg = _err(env, HEAD + f"stages:\n  source: {{seed: {seed}}}\n")
    assert ":6: stages.source.seed: an instance's seed is an integer" in msg
