"""The Blender add-on: `gloss blender-addon` builds it; headless Debian Blender drives it against
a live `gloss serve` (skipped with the reason where Blender is not installed)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from pipeline.store import Store
from stages.apps.blender_command import write_addon
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.sampling import sample_global_cameras
from stages.io.mesh_artifact import load_prepared
from tests.apps.scenes import one_view, true_texture
from tests.apps.serving import DAG, FAST, ROOT, gloss_serve, wait_job
from tests.apps.upstream import VIEW

BLENDER = shutil.which("blender")
XVFB_RUN = shutil.which("xvfb-run")


def test_the_addon_zip_holds_the_package_and_never_overwrites_silently(tmp_path):
    out = tmp_path / "gloss_blender.zip"
    members = write_addon(out)
    assert members == ["gloss_blender/__init__.py", "gloss_blender/client.py",
                       "gloss_blender/imagespace.py"]
    with zipfile.ZipFile(out) as zf:
        assert zf.namelist() == members
        assert b'bl_info = {' in zf.read("gloss_blender/__init__.py")
    first = out.read_bytes()
    with pytest.raises(FileExistsError, match="--force"):
        write_addon(out)
    assert out.read_bytes() == first
    write_addon(out, force=True)
    assert out.read_bytes() == first  # reproducible: fixed member times
    with pytest.raises(FileNotFoundError, match="not a folder"):
        write_addon(tmp_path / "missing" / "x.zip")
    cli = subprocess.run([sys.executable, "-m", "pipeline.cli", "blender-addon", "--out",
                          str(out)], capture_output=True, text=True, cwd=ROOT)
    assert cli.returncode == 2 and "exists: pass --force" in cli.stderr


def _addon_module(name):
    """A module of the add-on without Blender (the package's __init__ needs bpy; its client and
    imagespace do not)."""
    import importlib.util

    path = ROOT / "stages" / "apps" / "blender" / "gloss_blender" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"gloss_blender_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_addon_client_reports_server_errors_with_their_message():
    client = _addon_module("client")
    Client, ServerError, progress_text = client.Client, client.ServerError, client.progress_text
    with pytest.raises(ServerError, match="not an http:// URL"):
        Client("localhost:8765")
    with pytest.raises(ServerError, match="is `gloss serve` running"):
        Client("http://127.0.0.1:9", timeout=2).meshes()
    state = {"kind": "fill", "state": "running",
             "progress": {"desc": "batches", "done": 3, "total": 8, "left": 12.4}}
    assert progress_text(state) == "fill running: batches 3/8 (12 s left)"


def test_image_editor_view_coordinates_map_to_the_servers_pixels():
    """The Image Editor's view has the image in [0, 1] x [0, 1], v up; the server's pixels have
    y down from the top: the top-left corner is (0, 1) -> (0, 0)."""
    space = _addon_module("imagespace")
    assert space.view_to_pixel(0.0, 1.0, 192, 128) == (0.0, 0.0)
    assert space.view_to_pixel(0.25, 0.25, 192, 128) == (48.0, 96.0)
    assert space.view_to_pixel(1.5, -0.5, 192, 128) == (192.0, 128.0)  # clamped to the image
    assert space.view_to_pixel(*space.pixel_to_view(60.0, 50.0, 192, 128), 192, 128) == (
        60.0, 50.0)
    assert space.drag_rect((130.0, 20.0), (60.0, 120.0)) == (60.0, 20.0, 130.0, 120.0)


@pytest.mark.skipif(BLENDER is None or XVFB_RUN is None, reason="Blender or xvfb-run is not "
                    "installed (Debian: apt install blender xvfb; make setup installs them when "
                    "it can)")
def test_a_drag_in_the_image_editor_sets_the_rectangle_in_image_pixels(tmp_path):
    """Blender with a window (Xvfb): the Drag rectangle operator, started as its button starts
    it, follows a simulated drag from image pixel (60, 50) to (130, 120) of a 192 x 128 image
    in an Image Editor; the rectangle it sets is those pixels (to the half pixel the window's
    whole-pixel mouse positions allow), and drawing it raises nothing."""
    zip_path = tmp_path / "gloss_blender.zip"
    write_addon(zip_path)
    (tmp_path / "spec.json").write_text(json.dumps({"zip": str(zip_path), "out": str(tmp_path)}))
    env = {**os.environ, "HOME": str(tmp_path / "home"),
           "BLENDER_USER_SCRIPTS": str(tmp_path / "scripts"),
           "BLENDER_USER_CONFIG": str(tmp_path / "config")}
    run = subprocess.run([XVFB_RUN, "-a", BLENDER, "--factory-startup", "--enable-event-simulate",
                          "--python", str(ROOT / "tests" / "apps" / "blender_drag.py"), "--",
                          str(tmp_path / "spec.json")],
                         capture_output=True, text=True, env=env, timeout=300)
    output = run.stdout[-3000:] + run.stderr[-3000:]
    assert run.returncode == 0 and "Traceback" not in output, output
    drag = json.loads((tmp_path / "drag.json").read_text())
    assert np.allclose(drag["rect"], [60, 50, 130, 120], atol=0.75), drag
    assert drag["status"].startswith("rectangle "), drag  # not cancelled, nor refused


@pytest.mark.slow
@pytest.mark.skipif(BLENDER is None, reason="Blender is not installed (Debian: apt install "
                    "blender; make setup installs it when it can)")
def test_blender_fills_selected_faces_from_a_reference_and_undoes(tmp_path, monkeypatch):
    import httpx

    monkeypatch.setenv("GLOSS_SLOT_DIR", str(tmp_path / "slots"))
    (tmp_path / "dag.yaml").write_text(DAG)
    store = tmp_path / "store"
    zip_path = tmp_path / "gloss_blender.zip"
    write_addon(zip_path)
    with gloss_serve(tmp_path, store) as (base, printed):
        # the faces: a reference region the DAG's view sees best, and faces elsewhere to fill
        reply = httpx.post(f"{base}/api/sessions", json={"mesh": "ball"}).json()
        sid = reply["session"]["id"]
        wait_job(base, sid, reply["job"])
        data = httpx.get(f"{base}/api/sessions/{sid}/mesh.json").json()
        mesh = Mesh(np.array(data["vertices"], float), np.array(data["faces"]),
                    np.array(data["uv"], float))
        weights = one_view(mesh, RayCaster(mesh), true_texture(48)).face_weights
        order = np.argsort(weights)
        spec = {"zip": str(zip_path), "server": base, "mesh": "ball", "params": FAST,
                "reference_faces": [int(f) for f in order[::-1][:40]],
                "fill_faces": [int(f) for f in order[:60]], "rect": [60, 50, 130, 120],
                "view": VIEW,
                "region_fill_faces": [int(f) for f in order[60:90]], "out": str(tmp_path)}
        (tmp_path / "spec.json").write_text(json.dumps(spec))
        env = {**os.environ, "HOME": str(tmp_path / "home"),
               "BLENDER_USER_SCRIPTS": str(tmp_path / "scripts"),
               "BLENDER_USER_CONFIG": str(tmp_path / "config")}
        run = subprocess.run([BLENDER, "-b", "--factory-startup", "--python-exit-code", "1",
                              "--python", str(ROOT / "tests" / "apps" / "blender_drive.py"),
                              "--", str(tmp_path / "spec.json")],
                             capture_output=True, text=True, env=env, timeout=600)
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:] + "".join(printed)
        record = json.loads((tmp_path / "record.json").read_text())
        state = httpx.get(f"{base}/api/sessions/{record['session']}").json()["session"]
        texture = httpx.get(f"{base}/api/sessions/{record['session']}/texture.png").content
        view_png = httpx.get(f"{base}/api/sessions/{record['session']}/views/{VIEW}/image.png")
        sent = record["sent"]
        mine = httpx.get(f"{base}/api/sessions/{sent['session']}").json()["session"]
        mine_texture = httpx.get(f"{base}/api/sessions/{sent['session']}/texture.png").content
    assert record["faces"] == len(mesh.faces)  # the object's faces are the server's
    assert record["opened"] is None  # this DAG has no texture before the first fill
    assert record["filled"] == record["redone"] and record["undone"] is None
    assert tuple(record["filled"][1:]) == (48, 48)
    assert record["status"] == "fill done"
    # the view image in Blender is the server's, and the region's fill is on the material
    assert record["view_image"] == {"view": VIEW, "size": [192, 192],
                                    "sha256": hashlib.sha256(view_png.content).hexdigest()}
    assert record["rect"] == spec["rect"]
    assert record["region_filled"][0] == hashlib.sha256(texture).hexdigest()
    assert record["region_filled"][0] != record["filled"][0]
    assert state["cursor"] == 2 and {"reference", "retexture", "seen", "boxed"} <= set(
        state["brushes"])
    saved = json.loads((store / "sessions" / record["session"] / "session.json").read_text())
    brushes = saved["brushes"]
    assert brushes["reference"]["params"]["source"] == "view"
    assert brushes["retexture"]["params"]["source"] == "mesh"  # From Texture: the texture's
    assert record["face_view_default"] == "(brush)"  # the DAG's brush view until one is chosen
    assert brushes["reference"]["params"].get("view") is None  # the DAG's, by default
    seen = brushes["seen"]["params"]
    assert seen["view"] == VIEW and seen["source"] == "view"
    assert [(s["brush"], s["faces"]) for s in state["history"]] == [
        ("reference", len(spec["fill_faces"])), ("boxed", len(spec["region_fill_faces"]))]
    # the region's brush has the faces the view's camera sees in the rectangle
    boxed = brushes["boxed"]["params"]
    assert boxed["source"] == "view" and boxed["view"] == VIEW
    prepared = load_prepared(Store(store).output_path(
        saved["base_outputs"]["prepare_mesh"]["mesh"])).mesh
    camera = sample_global_cameras(1, np.random.default_rng(0), resolution=192)[0]
    seen = np.unique(render_gbuffer(prepared, camera, RayCaster(prepared)).face_id[50:120, 60:130])
    faces = np.loadtxt(store / boxed["faces"], dtype=np.int64, ndmin=1)
    assert len(faces) > 20 and np.array_equal(faces, seen[seen >= 0])
    # the object sent: uploaded, opened as a session of its own, filled
    assert mine["mesh"].startswith("upload-") and mine["cursor"] == 1
    assert sent["faces"] == mine["faces"] == record["sent_faces"]
    assert sent["source_hidden"] and sent["filled"][0] == hashlib.sha256(mine_texture).hexdigest()
