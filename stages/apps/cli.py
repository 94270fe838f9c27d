"""`gloss fill`: one fill of a mesh's texture outside a DAG run, as a pinned run of the store.

    gloss fill DAG --mesh ID (--faces FILE | --uv-mask IMAGE) [--brush INSTANCE]
               [--model INSTANCE] [--model-mesh ID] [--texture INSTANCE | --texture none]
               [--set NAME=VALUE]...

The DAG provides the mesh, model and brush (its instances `prepare_mesh`, `train` and
`make_brush` by default) and, optionally, the texture to fill (`complete` when the DAG has it).
The fill runs as one extra stage instance, `gloss_fill`, next to the DAG's own ones: what it
needs is restored from the store (or computed), the fill itself is cached by its inputs and
parameters like any run, and it is pinned so that `gloss gc` keeps it. The command prints where
the texture and the preview are: the content-addressed paths stay valid after later fills, so
any earlier result can be gone back to.

Registered through the `gloss.commands` entry point group: `register(subparsers, store_parent)`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

from pipeline.dag import Dag, DagError, Instance, Wire, load_dag, load_stage
from pipeline.executors import Executor, InlineExecutor
from pipeline.runner import Runner
from pipeline.store import Store

INSTANCE = "gloss_fill"


def register(subparsers: argparse._SubParsersAction, store_parent: argparse.ArgumentParser) -> None:
    """Add the `fill` command to `gloss`."""
    p = subparsers.add_parser(
        "fill",
        parents=[store_parent],
        help="fill selected faces of a mesh's texture with a brush (a pinned run)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dag", help="DAG file whose runs provide the mesh, model and brush")
    p.add_argument("--mesh", required=True, help="id of the mesh to fill")
    selection = p.add_mutually_exclusive_group(required=True)
    selection.add_argument("--faces", type=Path, help="text file of face indices")
    selection.add_argument("--uv-mask", type=Path, help="UV-space mask image, white = fill")
    add_instance_arguments(p, texture="instance whose texture to fill")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="another fill parameter, e.g. --set blend_margin=8 (value as YAML)",
    )
    # the fill runs in this process: let exit free its objects (OpenImageIO's bindings report
    # the ones a frozen collector leaves alive as leaks)
    p.set_defaults(fn=cmd_fill, freeze_at_exit=False)


def add_instance_arguments(p: argparse.ArgumentParser, texture: str) -> None:
    """The flags naming the DAG instances that provide the mesh, brush, model and texture (shared
    by `gloss fill` and `gloss serve`); `texture` says what the texture instance is for."""
    p.add_argument(
        "--mesh-instance",
        default="prepare_mesh",
        help="instance providing the prepared mesh (default: prepare_mesh)",
    )
    p.add_argument(
        "--brush", default="make_brush", help="instance providing the brush (default: make_brush)"
    )
    p.add_argument("--model", default="train", help="instance providing the model (default: train)")
    p.add_argument("--model-mesh", help="take the model trained on this mesh (transfer)")
    p.add_argument(
        "--texture",
        help=f"{texture}, or 'none' (default: complete when the DAG has it, else none)",
    )


def cmd_fill(args: argparse.Namespace) -> int:
    """Run the fill and print where its outputs are."""
    import yaml
    from pydantic import ValidationError

    params: dict[str, Any] = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep:
            return _fail(f"--set takes NAME=VALUE, got {item!r}")
        params[name] = yaml.safe_load(value)
    if args.faces is not None:
        params["faces"] = args.faces.resolve()
    if args.uv_mask is not None:
        params["uv_mask"] = args.uv_mask.resolve()
    for key in ("faces", "uv_mask"):
        if params.get(key) is not None and not Path(params[key]).is_file():
            return _fail(f"{key} file not found: {params[key]}")
    try:
        dag = fill_dag(
            load_dag(args.dag),
            args.mesh,
            params,
            mesh=args.mesh_instance,
            model=args.model,
            model_mesh=args.model_mesh,
            brush=args.brush,
            texture=args.texture,
        )
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(x) for x in err["loc"]) or "parameters"
        return _fail(f"fill parameter {where}: {err['msg']} (got {err.get('input')!r})")
    except (DagError, LookupError, ValueError) as exc:
        return _fail(str(exc))
    store = Store(args.store)
    key, outputs, error = run_pinned(dag, store, args.mesh, InlineExecutor())
    if error:
        return _fail(error, 1)
    print(f"fill of {args.mesh}: run {key[:16]} (pinned)")
    for name, (view, content) in outputs.items():
        print(f"  {name}: {os.path.relpath(content)}")
        print(f"  {' ' * len(name)}  latest: {os.path.relpath(view)}")
    return 0


def fill_dag(
    dag: Dag,
    mesh_id: str,
    params: dict[str, Any],
    *,
    mesh: str = "prepare_mesh",
    model: str = "train",
    model_mesh: str | None = None,
    brush: str = "make_brush",
    texture: str | None = None,
) -> Dag:
    """`dag` plus the instance `gloss_fill` of the fill stage, wired to the named instances
    (`texture` None: `complete` when the DAG has it; "none": no current texture), under the DAG
    name `<name>-fill` so that its run records stay apart from the DAG's."""
    if mesh_id not in dag.mesh_ids:
        raise LookupError(
            f"no mesh {mesh_id!r} in {dag.path.name}; meshes: {', '.join(dag.mesh_ids[:20])}"
        )
    stage = load_stage("stages", "fill")
    if texture is None:
        texture = "complete" if "complete" in dag.instances else "none"
    wiring: dict[str, Wire | None] = {
        "mesh": _wire(dag, mesh, "mesh", "--mesh-instance"),
        "model": _wire(dag, model, "model", "--model", model_mesh),
        "brush": _wire(dag, brush, "brush", "--brush"),
        "texture": None if texture == "none" else _wire(dag, texture, "texture", "--texture"),
    }
    stage.params(**params)  # report bad parameters before anything runs
    instance = Instance(INSTANCE, stage, params, wiring, meshes=[mesh_id])
    return dataclasses.replace(
        dag,
        name=f"{dag.name}-fill",
        instances={**dag.instances, INSTANCE: instance},
        _params_cache={},
    )


def run_pinned(
    dag: Dag, store: Store, mesh_id: str, executor: Executor
) -> tuple[str, dict[str, tuple[Path, Path]], str | None]:
    """Run `gloss_fill` of `dag` (from `fill_dag`) for one mesh as a pinned run.

    returns (run key, {output: (latest view path, content path)}, error message or None)
    """
    runner = Runner(dag, store, executor, targets=[INSTANCE], meshes=[mesh_id], pinned=True)
    summary = runner.run()
    node = runner.plan.by_id()[f"{INSTANCE}@{mesh_id}"]
    if not summary.ok:
        failed = summary.failures[0] if summary.failures else node
        return node.key or "", {}, f"{failed.id} failed: {failed.error} (log: {failed.log})"
    views = runner.outputs_of(node)
    outputs = {
        name: (views[name], store.output_path(record)) for name, record in node.outputs.items()
    }
    return node.key, outputs, None


def _wire(dag: Dag, instance: str, output: str, flag: str, mesh: str | None = None) -> Wire:
    if instance not in dag.instances:
        raise LookupError(
            f"{dag.path.name} has no instance {instance!r} to take the {output} "
            f"from; name the instance with {flag}"
        )
    stage = dag.instances[instance].stage
    if output not in stage.outputs:
        raise LookupError(
            f"instance {instance!r} (stage {stage.name!r}) has no output "
            f"{output!r}; outputs: {', '.join(stage.outputs)}"
        )
    if mesh is not None and mesh not in dag.mesh_ids:
        raise LookupError(f"no mesh {mesh!r} in {dag.path.name} to take the model from")
    return Wire(instance, output, mesh)


def _fail(message: str, code: int = 2) -> int:
    print(f"gloss fill: error: {message}", file=sys.stderr)
    return code
