"""Training-data generation speed: views per second of generate_views, delight and backproject,
and patches per second of build_patches, on the bundled fish; and the smoke DAG's wall time up
to build_patches in a fresh store (aim: under 2 minutes on this 2-core machine).

    python bench/datagen.py [--views 16] [--patches-per-view 64]

Stage times are the runs' own seconds from their manifests (one inline run each). The last line
is one JSON object with generate_views_per_s, delight_views_per_s, backproject_views_per_s,
patches_per_s and smoke_to_patches_s.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.dag import load_dag  # noqa: E402
from pipeline.executors import InlineExecutor  # noqa: E402
from pipeline.runner import Runner  # noqa: E402
from pipeline.store import Store  # noqa: E402

DAG = """
name: datagen
seed: 0
meshes: [{{path: {fish}}}]
stages:
  prepare_mesh: {{params: {{texture_size: 1024}}}}
  sample_cameras: {{params: {{count: {views}, resolution: 512, eval_fraction: 0.1,
                              test_fraction: 0.1}}}}
  render_controls: {{}}
  prompts: {{params: {{count: {views}}}}}
  generate_views: {{}}
  delight: {{}}
  backproject: {{}}
  build_patches: {{params: {{patches_per_view: {patches}}}}}
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--patches-per-view", type=int, default=64)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        dag = root / "datagen.yaml"
        dag.write_text(DAG.format(fish=REPO / "dags/assets/fish/fish.obj", views=args.views,
                                  patches=args.patches_per_view))
        summary = Runner(load_dag(dag), Store(root / "store"), InlineExecutor()).run()
        if not summary.ok:
            raise SystemExit(f"datagen DAG failed: {[(n.id, n.error) for n in summary.failures]}")
        seconds = {n.instance.name: n.seconds for n in summary.nodes}
        index = json.loads((Store(root / "store").output_path(
            next(n for n in summary.nodes if n.instance.name == "build_patches")
            .outputs["patch_shards"]) / "index.json").read_text())
        patches = sum(e["count"] for s in index["splits"].values() for e in s)
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(REPO / "dags/smoke.yaml"),
                        "build_patches", "--store", str(root / "smoke"), "-q"], check=True,
                       cwd=REPO)
        smoke = time.perf_counter() - start
    result = {
        "views": args.views,
        "generate_views_per_s": round(args.views / seconds["generate_views"], 3),
        "delight_views_per_s": round(args.views / seconds["delight"], 3),
        "backproject_views_per_s": round(args.views / seconds["backproject"], 3),
        "patches": patches,
        "patches_per_s": round(patches / seconds["build_patches"], 2),
        "smoke_to_patches_s": round(smoke, 2),
        "stage_seconds": {k: round(v, 3) for k, v in seconds.items()},
    }
    for name in ("prepare_mesh", "render_controls", "generate_views", "delight", "backproject",
                 "build_patches"):
        print(f"{name:<16} {seconds[name]:7.2f} s")
    print(f"fish, {args.views} views at 512^2, 1024^2 textures: "
          f"{result['generate_views_per_s']} generated, {result['delight_views_per_s']} de-lit, "
          f"{result['backproject_views_per_s']} back-projected views/s; "
          f"{result['patches_per_s']} patches/s ({patches} patches)")
    print(f"smoke DAG to build_patches in a fresh store: {smoke:.1f} s")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
