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

from stages.apps.blender_command import write_addon
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import RayCaster
from tests.apps.scenes import one_view, true_texture
from tests.apps.serving import DAG, FAST, ROOT, gloss_serve, wait_job

BLENDER = shutil.which("blender")


def test_the_addon_zip_holds_the_package_and_never_overwrites_silently(tmp_path):
    out = tmp_path / "gloss_blender.zip"
    members = write_addon(out)
    assert members == ["gloss_blender/__init__.py", "gloss_blender/client.py"]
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


def test_the_addon_client_reports_server_errors_with_their_message():
    import importlib.util

    path = ROOT / "stages" / "apps" / "blender" / "gloss_blender" / "client.py"
    spec = importlib.util.spec_from_file_location("gloss_blender_client", path)
    client = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(client)  # the package's __init__ needs bpy; the client does not
    Client, ServerError, progress_text = client.Client, client.ServerError, client.progress_text
    with pytest.raises(ServerError, match="not an http:// URL"):
        Client("localhost:8765")
    with pytest.raises(ServerError, match="is `gloss serve` running"):
        Client("http://127.0.0.1:9", timeout=2).meshes()
    state = {"kind": "fill", "state": "running",
             "progress": {"desc": "batches", "done": 3, "total": 8, "left": 12.4}}
    assert progress_text(state) == "fill running: batches 3/8 (12 s left)"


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
                "fill_faces": [int(f) for f in order[:60]], "out": str(tmp_path)}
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
        sent = record["sent"]
        mine = httpx.get(f"{base}/api/sessions/{sent['session']}").json()["session"]
        mine_texture = httpx.get(f"{base}/api/sessions/{sent['session']}/texture.png").content
    assert record["faces"] == len(mesh.faces)  # the object's faces are the server's
    assert record["opened"] is None  # this DAG has no texture before the first fill
    digest = hashlib.sha256(texture).hexdigest()
    assert record["filled"][0] == digest and record["redone"][0] == digest
    assert record["undone"] is None
    assert tuple(record["filled"][1:]) == (48, 48)
    assert record["status"] == "fill done"
    assert state["cursor"] == 1 and {"reference", "retexture"} <= set(state["brushes"])
    brushes = json.loads((store / "sessions" / record["session"] / "session.json").read_text())[
        "brushes"]
    assert brushes["reference"]["params"]["source"] == "view"
    assert brushes["retexture"]["params"]["source"] == "mesh"  # From Texture: the texture's
    assert state["history"][-1]["brush"] == "reference"
    assert state["history"][-1]["faces"] == len(spec["fill_faces"])
    # the object sent: uploaded, opened as a session of its own, filled
    assert mine["mesh"].startswith("upload-") and mine["cursor"] == 1
    assert sent["faces"] == mine["faces"] == record["sent_faces"]
    assert sent["source_hidden"] and sent["filled"][0] == hashlib.sha256(mine_texture).hexdigest()
