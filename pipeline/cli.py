"""`gloss`: run, inspect and maintain DAGs and their store.

  gloss run DAG [TARGET...] [--mesh ID]... [--jobs N] [--executor inline|local|ray]
                [--keep-going | --stop-on-failure] [--force INSTANCE]... [--remote URL]
  gloss status DAG [TARGET...] [--mesh ID]... [--json]     exit 1 when work is pending
  gloss explain DAG INSTANCE [--mesh ID]                   what changed in the key, field by field
  gloss lineage PATH_OR_DIGEST                             which runs made it, from which inputs
  gloss gc [--dry-run]                                     delete what no DAG's latest runs use
  gloss pin PATH_OR_DIGEST [--note TEXT] | unpin ... | pins
  gloss verify [--repair]                                  check every output of every run
  gloss push DAG... [--remote URL]                         upload the DAGs' finished runs
  gloss pull DAG... [--remote URL]                         download them into the store

Every command takes --store PATH (default: $GLOSS_STORE or ./artifacts); run, push and pull take
--remote URL (default: $GLOSS_REMOTE), a shared cache that run restores from before computing.
Commands that other packages add (e.g. `gloss fill`) are found through the `gloss.commands`
entry point group.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

from .dag import DagError, load_dag, suggest
from .display import make_display
from .executors import make_executor
from .plan import PlanError
from .remote import Remote, RemoteError
from .runner import Runner
from .slots import SlotSettingError
from .store import Store

HEX = re.compile(r"^[0-9a-f]{6,64}$")


def default_store() -> str:
    return os.environ.get("GLOSS_STORE", "artifacts")


def _store(args: argparse.Namespace, write: bool = False) -> Store:
    """The store --store names; with `write` (run, pull) created if missing and checked
    writable (a probe file made and removed), so a store that cannot be written fails before
    any stage runs."""
    path = Path(args.store)
    if path.exists() and not path.is_dir():
        raise LookupError(f"--store {args.store} is a file, not a store folder: name a folder "
                          "(it is created if missing) with --store or $GLOSS_STORE")
    if write:
        try:
            path.mkdir(parents=True, exist_ok=True)
            tempfile.NamedTemporaryFile(dir=path, prefix=".gloss-probe-").close()
        except OSError as exc:
            raise LookupError(f"--store {args.store} cannot be written ({exc.strerror}): give "
                              "a folder you can write with --store or $GLOSS_STORE, or fix its "
                              "permissions") from None
    return Store(path)


def _remote(args: argparse.Namespace, required: bool = False) -> Remote | None:
    """The remote cache that --remote or $GLOSS_REMOTE names (checked reachable), or None."""
    if not args.remote:
        if required:
            raise RemoteError(f"gloss {args.command} needs a remote: give --remote URL (a "
                              "folder, file:///path or s3://bucket/prefix) or set GLOSS_REMOTE")
        return None
    return Remote(args.remote)


def _warn(lines: list[str]) -> None:
    for line in lines:
        print(f"gloss: warning: {line}", file=sys.stderr)


def _slots(text: str) -> int:
    """--jobs: a positive whole number of CPU slots."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a number of CPU slots: give a whole number of at least 1, or leave "
            "--jobs out to use every CPU")
    return value


def _fail(message: str, code: int = 2) -> int:
    print(f"gloss: error: {message}", file=sys.stderr)
    return code


def cmd_run(args: argparse.Namespace) -> int:
    dag = load_dag(args.dag, Store(args.store).declarations_path)
    store = _store(args, write=True)
    remote = _remote(args)
    if remote and not remote.holds_runs:
        _warn([f"remote {remote} holds no runs yet (nothing was pushed there): runs missing "
               "from the store are computed"])
    jobs = args.jobs or os.cpu_count() or 1
    executor = make_executor(args.executor, jobs, args.ray_address)
    display = make_display("quiet" if args.quiet else args.display, jobs)
    try:
        runner = Runner(dag, store, executor, targets=args.targets, meshes=args.mesh,
                        force=args.force, keep_going=args.keep_going, display=display,
                        echo_log=args.verbose, remote=remote)
        summary = runner.run()
    finally:
        executor.shutdown()
    if remote:
        _warn(remote.pulled.problems)
    if not args.quiet:
        used = {id(d) for m in runner.plan.nodes for d in m.upstream()}
        sinks = [n for n in runner.plan.nodes if n.outputs and id(n) not in used]
        if sinks and len(sinks) <= 12:
            print("outputs:")
            for node in sinks:
                for name, path in runner.outputs_of(node).items():
                    print(f"  {node.id}.{name}: {os.path.relpath(path)}")
    print(summary.line())
    return 0 if summary.ok else 1


def cmd_status(args: argparse.Namespace) -> int:
    dag = load_dag(args.dag, Store(args.store).declarations_path)
    runner = Runner(dag, _store(args), targets=args.targets, meshes=args.mesh)
    statuses = runner.status()
    pending = [s for s in statuses if s.state != "cached"]
    if args.json:
        print(json.dumps([{"stage": s.node.instance.name, "mesh": s.node.mesh_id,
                           "state": s.state, "key": s.node.key, "reasons": s.reasons}
                          for s in statuses], indent=1))
    else:
        per: dict[str, list[int]] = {}
        for s in statuses:
            counts = per.setdefault(s.node.instance.name, [0, 0])
            counts[s.state != "cached"] += 1
        for name, (cached, will) in per.items():
            print(f"{name:<28} cached={cached} will-run={will}")
        for s in pending[: args.limit]:
            print(f"  will run {s.node.id}: {'; '.join(s.reasons)}")
        if len(pending) > args.limit:
            print(f"  ... and {len(pending) - args.limit} more (use --json for all)")
        print(f"pending={len(pending)} cached={len(statuses) - len(pending)}")
    return 1 if pending else 0


def cmd_explain(args: argparse.Namespace) -> int:
    dag = load_dag(args.dag, Store(args.store).declarations_path)
    if args.instance not in dag.instances:
        return _fail(f"no stage instance {args.instance!r} in {args.dag}; "
                     f"{suggest(args.instance, list(dag.instances))}"
                     f"instances: {', '.join(dag.instances)}")
    inst = dag.instances[args.instance]
    mesh = None if inst.stage.scope == "all_meshes" else args.mesh
    meshes = dag.instance_meshes(args.instance)
    if mesh is not None and mesh not in meshes:
        return _fail(f"{args.instance} does not run for mesh {mesh!r}; "
                     f"{suggest(mesh, meshes)}its meshes: {', '.join(meshes)}")
    if inst.stage.scope == "per_mesh" and mesh is None:
        if len(meshes) != 1:
            return _fail(f"this stage runs per mesh: give --mesh ID (one of {', '.join(meshes)})")
        mesh = meshes[0]
    runner = Runner(dag, _store(args), targets=[args.instance],
                    meshes=[mesh] if mesh else None)
    for line in runner.explain(args.instance, mesh):
        print(line)
    return 0


def resolve_key(store: Store, ref: str) -> str:
    """A run key from a path in the store, a file anywhere, an output digest or a run key."""
    path = Path(ref)
    if path.exists():
        digest = store.digest_of_path(path) or store.stat_cache.digest(path)
        key = store.producer_of(digest)
        if key is None:
            raise LookupError(f"{ref} (digest {digest[:16]}) was not produced by any run in "
                              f"{store.root}")
        return key
    if not HEX.match(ref):
        raise LookupError(f"{ref!r} is neither an existing path nor a hex digest or key")
    if store.manifest_path(ref).exists():
        return ref
    if (key := store.producer_of(ref)) is not None:
        return key
    hits = sorted({p.stem for p in (store.root / "runs").glob(f"{ref[:2]}/{ref}*.json")} |
                  {p.read_text().strip() for p in (store.root / "producers").glob(
                      f"{ref[:2]}/{ref}*")})
    if len(hits) == 1:
        return hits[0]
    if hits:
        raise LookupError(f"{ref!r} is ambiguous ({len(hits)} matches); give more characters")
    raise LookupError(f"no run or output with digest {ref!r} in {store.root}")


def _lineage(store: Store, key: str, depth: int, seen: set[str], indent: str = "") -> None:
    manifest = store.read_manifest(key)
    if manifest is None:
        print(f"{indent}run {key[:16]} (manifest gone: removed by gc?)")
        return
    run = f"run {key[:16]} {manifest['instance']}@{manifest['mesh'] or '*'}"
    if key in seen:
        print(f"{indent}{run} (shown above)")
        return
    seen.add(key)
    when = time.strftime("%Y-%m-%d %H:%M", time.localtime(manifest["timings"]["started"]))
    print(f"{indent}{run} (stage {manifest['stage']}, dag {manifest['dag']}, {when}, "
          f"{manifest['timings']['seconds']:.2f} s)")
    outs = ", ".join(f"{n} {r['digest'][:12]}" for n, r in manifest["outputs"].items())
    print(f"{indent}  outputs: {outs}")
    for name, entry in manifest["inputs"].items():
        if entry is None:
            print(f"{indent}  input {name}: none")
        elif entry.get("source") == "mesh":
            what = entry["path"] or f"generated {json.dumps(entry['generate'])}"
            print(f"{indent}  input {name}: mesh source {what}")
        else:
            for mesh, digest in entry["digests"].items():
                producer = entry["keys"][mesh]
                if not store.manifest_path(producer).exists():  # superseded and collected:
                    producer = store.producer_of(digest)  # the run that now holds the content
                print(f"{indent}  input {name} ({mesh}) {digest[:12]} <- {entry['source']}")
                if producer and depth > 1:
                    _lineage(store, producer, depth - 1, seen, indent + "    ")


def cmd_lineage(args: argparse.Namespace) -> int:
    store = _store(args)
    key = resolve_key(store, args.ref)
    _lineage(store, key, args.depth, set())
    return 0


def cmd_gc(args: argparse.Namespace) -> int:
    report = _store(args).gc(dry_run=args.dry_run)
    verb = "would delete" if args.dry_run else "deleted"
    print(f"kept {report.kept_runs} runs; {verb} {report.manifests} runs, {report.outputs} "
          f"outputs, {report.blobs} blobs, {report.other} other files "
          f"({report.bytes / 1e6:.1f} MB)")
    return 0


def cmd_pin(args: argparse.Namespace) -> int:
    store = _store(args)
    key = resolve_key(store, args.ref)
    store.set_pin(key, args.note or "pinned by user")
    print(f"pinned run {key[:16]}")
    return 0


def cmd_unpin(args: argparse.Namespace) -> int:
    store = _store(args)
    key = resolve_key(store, args.ref)
    if key not in store.pins():
        return _fail(f"run {key[:16]} is not pinned", 1)
    store.set_pin(key, None)
    print(f"unpinned run {key[:16]}")
    return 0


def cmd_pins(args: argparse.Namespace) -> int:
    store = _store(args)
    for key, note in store.pins().items():
        manifest = store.read_manifest(key) or {}
        print(f"{key[:16]} {manifest.get('instance', '?')}@{manifest.get('mesh') or '*'}: {note}")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    problems = _store(args).verify(repair=args.repair)
    for problem in problems:
        print(f"{problem}" + (" (removed)" if args.repair else ""))
    runs = sorted({p.run for p in problems if p.key})
    print(f"verify: {len(problems)} problem(s) in {len(runs)} run(s)")
    if runs:
        print(("the next run redoes: " if args.repair else "`gloss verify --repair` removes "
               "them; the next run then redoes: ") + ", ".join(runs))
    return 1 if problems else 0


def cmd_push(args: argparse.Namespace) -> int:
    """Upload every finished run of each DAG's current plan (what `status` calls cached)."""
    remote = _remote(args, required=True)
    store = _store(args)
    for path in args.dags:
        runner = Runner(load_dag(path, store.declarations_path), store)
        statuses = runner.status()
        finished = [s.node.key for s in statuses if s.state == "cached"]
        report = remote.push(store, finished)
        print(f"{path}: pushed {report.counts()} to {remote}; {report.present} runs already "
              f"there; {len(statuses) - len(finished)} runs not finished here (`gloss run` them "
              "first)")
    return 0


def cmd_pull(args: argparse.Namespace) -> int:
    """Download every run of each DAG's current plan that the store lacks and the remote holds."""
    remote = _remote(args, required=True)
    store = _store(args, write=True)
    for path in args.dags:
        runner = Runner(load_dag(path, store.declarations_path), store, remote=remote)
        missing = runner.pull()
        pulled = sum(node.from_remote for node in runner.plan.nodes)
        local = len(runner.plan.nodes) - len(missing) - pulled
        print(f"{path}: pulled {pulled} runs; {local} runs already in the store; "
              f"{len(missing)} runs not on the remote")
    print(f"pulled {remote.pulled.counts()} from {remote}")
    _warn(remote.pulled.problems)
    if remote.broken:
        return _fail(f"pull from {remote} stopped: {remote.broken}; what arrived is kept, "
                     "pull again for the rest")
    return 1 if remote.pulled.problems else 0


def build_parser(plugins: bool = True) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gloss", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    store_opt = argparse.ArgumentParser(add_help=False)
    store_opt.add_argument("--store", default=default_store(),
                           help="artifact store (default: $GLOSS_STORE or ./artifacts)")
    remote_opt = argparse.ArgumentParser(add_help=False)
    remote_opt.add_argument("--remote", default=os.environ.get("GLOSS_REMOTE"),
                            help="shared remote cache: a folder, file:///path or "
                                 "s3://bucket/prefix (default: $GLOSS_REMOTE)")

    def dag_cmd(name: str, help_: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_, parents=[store_opt])
        p.add_argument("dag", help="DAG file, e.g. dags/smoke.yaml")
        return p

    p = sub.add_parser("run", help="run a DAG (or the targets' part of it)",
                       parents=[store_opt, remote_opt])
    p.add_argument("dag", help="DAG file, e.g. dags/smoke.yaml")
    p.add_argument("targets", nargs="*", help="stage instances to run (with what they need)")
    p.add_argument("--mesh", action="append", help="only this mesh (repeatable)")
    p.add_argument("--jobs", "-j", type=_slots, default=None,
                   help="CPU slots of this run, at least 1 (default: all); all gloss "
                        "processes on the machine share $GLOSS_MACHINE_SLOTS (default: all CPUs)")
    p.add_argument("--executor", choices=["inline", "local", "ray"], default="local")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster to join (default: $RAY_ADDRESS, else a local cluster)")
    kg = p.add_mutually_exclusive_group()
    kg.add_argument("--keep-going", dest="keep_going", action="store_true", default=None,
                    help="go on with other meshes after a failure (default: the DAG's keep_going)")
    kg.add_argument("--stop-on-failure", dest="keep_going", action="store_false")
    p.add_argument("--force", action="append", default=[],
                   help="re-run this instance even if cached (repeatable)")
    p.add_argument("--display", choices=["auto", "rich", "plain"], default="auto")
    p.add_argument("--quiet", "-q", action="store_true", help="print only the summary line")
    p.add_argument("--verbose", "-v", action="store_true", help="echo stage logs to stderr")
    p.set_defaults(fn=cmd_run)

    p = dag_cmd("status", "what is cached and what would run, and why (exit 1 if pending)")
    p.add_argument("targets", nargs="*")
    p.add_argument("--mesh", action="append")
    p.add_argument("--json", action="store_true")
    p.add_argument("--limit", type=int, default=20, help="pending runs listed (default 20)")
    p.set_defaults(fn=cmd_status)

    p = dag_cmd("explain", "what changed in a run's key since its last run")
    p.add_argument("instance")
    p.add_argument("--mesh")
    p.set_defaults(fn=cmd_explain)

    p = sub.add_parser("lineage", help="which runs made an artifact", parents=[store_opt])
    p.add_argument("ref", help="a path (views/... or any file) or a digest / run key")
    p.add_argument("--depth", type=int, default=20)
    p.set_defaults(fn=cmd_lineage)

    p = sub.add_parser("gc", help="delete what no DAG's latest runs or pins use",
                       parents=[store_opt])
    p.add_argument("--dry-run", action="store_true")
    p.set_defaults(fn=cmd_gc)

    p = sub.add_parser("pin", help="keep a run's artifacts through gc", parents=[store_opt])
    p.add_argument("ref")
    p.add_argument("--note")
    p.set_defaults(fn=cmd_pin)
    p = sub.add_parser("unpin", help="let gc collect a pinned run again", parents=[store_opt])
    p.add_argument("ref")
    p.set_defaults(fn=cmd_unpin)
    p = sub.add_parser("pins", help="list pinned runs", parents=[store_opt])
    p.set_defaults(fn=cmd_pins)

    p = sub.add_parser("verify", help="check every output of every run (present, size, content)",
                       parents=[store_opt])
    p.add_argument("--repair", action="store_true",
                   help="remove what is bad, so the next run redoes those runs")
    p.set_defaults(fn=cmd_verify)

    p = sub.add_parser("push", help="upload the DAGs' finished runs to the remote cache",
                       parents=[store_opt, remote_opt])
    p.add_argument("dags", nargs="+", metavar="DAG", help="DAG files, e.g. dags/smoke.yaml")
    p.set_defaults(fn=cmd_push)
    p = sub.add_parser("pull", help="download the DAGs' runs from the remote cache",
                       parents=[store_opt, remote_opt])
    p.add_argument("dags", nargs="+", metavar="DAG", help="DAG files, e.g. dags/smoke.yaml")
    p.set_defaults(fn=cmd_pull)

    if plugins:
        from importlib.metadata import entry_points

        for ep in entry_points(group="gloss.commands"):
            ep.load()(sub, store_opt)
    return parser


BUILTIN = {"run", "status", "explain", "lineage", "gc", "pin", "unpin", "pins", "verify",
           "push", "pull"}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Commands added by other packages are loaded only when asked for (keeps `gloss run` fast).
    parser = build_parser(plugins=not (argv and argv[0] in BUILTIN))
    args, extra = parser.parse_known_args(argv)
    # argparse stops a `nargs="*"` positional at the first option, so targets given after the
    # options (`gloss run DAG --mesh a train`) come back as extra words: they are targets too.
    if extra and hasattr(args, "targets") and not any(e.startswith("-") for e in extra):
        args.targets = [*args.targets, *extra]
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return args.fn(args)
    except (DagError, PlanError, SlotSettingError, RemoteError) as exc:
        return _fail(str(exc))
    except LookupError as exc:
        return _fail(str(exc))
    except (ConnectionError, ImportError) as exc:  # e.g. a bad --ray-address, Ray not installed
        return _fail(f"{type(exc).__name__}: {exc}")
    except KeyboardInterrupt:
        return _fail("interrupted", 130)
    finally:
        # The process exits next: frozen objects are left out of the collector's last walk over
        # everything (a 9000-run plan and its record: about 0.015 s). A command that ran stages
        # in this process sets freeze_at_exit=False, so that their extension objects are freed.
        if getattr(args, "freeze_at_exit", True):
            gc.freeze()


if __name__ == "__main__":
    sys.exit(main())
