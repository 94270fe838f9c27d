"""The `gloss serve` command (the server is `stages.apps.serve`; see its docstring).

Registered through the `gloss.commands` entry point group: `register(subparsers, store_parent)`.
FastAPI and uvicorn (the `serve` extra) are imported only when the command runs.
"""

from __future__ import annotations

import argparse
import secrets
import sys

from stages.apps.cli import add_instance_arguments

SERVE_DOC = """gloss serve: interactive texturing over a DAG's runs, on HTTP and WebSocket.

    gloss serve --dag DAG [--store PATH] [--host 127.0.0.1] [--port 8765] [--max-workers 4]
                [--mesh-instance I] [--model I] [--model-mesh ID] [--brush I] [--texture I|none]

Binds to 127.0.0.1 by default; any other address needs the token printed at start. The
endpoints and messages are in README.md, "Interactive texturing (gloss serve)"."""


def register(subparsers: argparse._SubParsersAction, store_parent: argparse.ArgumentParser) -> None:
    """Add the `serve` command to `gloss`."""
    p = subparsers.add_parser(
        "serve",
        parents=[store_parent],
        help="serve interactive texturing (fill, undo, export) over HTTP and WebSocket",
        description=SERVE_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--dag", required=True, help="DAG file whose runs provide mesh, model, brush")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1; any other needs the token)",
    )
    p.add_argument("--port", type=int, default=8765, help="port (default 8765)")
    p.add_argument(
        "--max-workers",
        type=int,
        default=4,
        help="warm worker processes at once, one per active session, each holding its model "
        "(default 4)",
    )
    add_instance_arguments(p, texture="instance whose texture sessions start from")
    p.set_defaults(fn=cmd_serve)


def cmd_serve(args: argparse.Namespace) -> int:
    from stages.apps.sessions import SPARE_NAME, Worker

    # The spare worker first: it imports torch and the fill (seconds) while this process
    # imports the server and reads the DAG, so that a session opened as soon as the server
    # answers finds it (nearly) ready.
    spare = Worker(SPARE_NAME)
    spare.ready()
    try:
        return _serve(args, spare)
    finally:
        spare.stop()  # a no-op when the server has stopped it already


def _serve(args: argparse.Namespace, spare) -> int:
    try:
        import uvicorn

        from stages.apps.serve import MAX_BODY, create_app, is_loopback
        from stages.apps.sessions import Base
    except ImportError as exc:
        print(
            f"gloss serve: error: {exc}; install the serve extra: pip install -e '.[serve]'",
            file=sys.stderr,
        )
        return 2
    from pipeline.dag import DagError, load_dag

    try:
        dag = load_dag(args.dag)
        texture = args.texture or ("complete" if "complete" in dag.instances else "none")
        base = Base(
            args.mesh_instance,
            args.model,
            args.model_mesh,
            args.brush,
            None if texture == "none" else texture,
        )
        token = None if is_loopback(args.host) else secrets.token_urlsafe(24)
        app = create_app(args.store, args.dag, base, token=token, max_workers=args.max_workers,
                         spare=spare)
    except (DagError, LookupError, ValueError) as exc:
        print(f"gloss serve: error: {exc}", file=sys.stderr)
        return 2
    if token is not None:
        print(
            f"gloss serve: {args.host} is not a loopback address: every request needs\n"
            f"  Authorization: Bearer {token}",
            flush=True,
        )
    page = f"http://{args.host}:{args.port}/" + (f"#token={token}" if token else "")
    print(f"gloss serve: {page} (store {args.store}, DAG {args.dag})", flush=True)
    uvicorn.run(app, host=args.host, port=args.port, ws_max_size=MAX_BODY, log_level="warning")
    return 0
