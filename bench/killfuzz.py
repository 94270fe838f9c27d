"""Crash safety under fire: SIGKILL `gloss run` at random moments and check the store each time.

The DAG is made of toy engine stages (tests/engine/stages; no torch): per mesh `source`,
`double` (a file and a folder) and two `burst` runs, each writing a folder of 12 or 6 files and
two more files slowly, over a seeded 0.05-0.3 s, so that kills land mid-write and mid-publish;
then an all-meshes `summary`. In a fresh temporary store `gloss run --jobs 2` is started as a
subprocess in a process group of its own and, after a seeded random wait (between the moment a
reference run's driver starts scheduling and the end of that whole run), the whole group (driver
and workers) is SIGKILLed, until `--kills` kills have landed. Publication takes milliseconds of
a run's second, so a seeded share of the kills (`--aim`, default 0.3) is aimed at it instead:
the fuzz watches tmp/ for a `burst` run that has written its last file and kills 0-8 ms later.
Killed runs follow each other with no clean run between: each starts on the debris the last one
left (locks of dead processes, work folders in tmp/, blobs and outputs without a manifest) and
may itself be killed while it recovers, which reaches more states than a clean re-run after
every kill would; the clean run at the end then shows that the store still converges to the
right result. A run that finishes before its kill ends an epoch; the next epoch is the same DAG
under another name with another seed, so every key changes and there is work to kill again. One
extra run, the first of an epoch once half the kills have landed, is interrupted with SIGINT
(Ctrl-C to the group) once a run has finished in it.

After every kill the store is checked:
- corrupt: a published output file or blob whose bytes do not match its digest (`Store.verify`,
  what `gloss verify` calls), or an output file under outputs/ that does not hash to its name;
- half_published: a run recorded as done (a manifest, or a node of a DAG run record) that lacks
  one of its stage's declared outputs or one of their files, an output folder under outputs/
  whose files do not make up its digest, or a view link (views/, the published paths) that is
  dangling or points to an output no manifest records. (An intact output under outputs/ that no
  manifest records yet is how publication works: blobs and outputs first, the manifest last.)
At the end the last epoch's DAG runs once more without a kill and must succeed (`failed_runs`
counts the runs that failed without being killed; the earlier epochs each finished in a run of
their own); `tmp_left` counts what is left in the store's tmp/ after that;
`final_digests_match` compares the output digests of every run (by key, and per DAG run record)
with a reference store where the same DAGs ran without kills; `sigint_record` says the
interrupted run exited 130 and its DAG run record holds every run that had finished in it
(null: the run ended before the Ctrl-C). The line before the JSON counts what the kills left
behind (work folders, staging entries, outputs published just before a kill and not yet in a
manifest): where the kills landed. Progress goes to stdout; the last line is one JSON object
{kills, corrupt, half_published, final_digests_match, tmp_left, sigint_record, failed_runs,
finished_before_kill, epochs, runs, seconds}.

    python bench/killfuzz.py [--kills 100] [--jobs 2] [--seed 0] [--meshes 3] [--aim 0.3]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from pipeline.hashing import digest_file, tree_digest  # noqa: E402
from pipeline.store import Store  # noqa: E402

# The declared outputs of each stage of the DAG (checked against every manifest).
DECLARED = {
    "source": {"data"},
    "double": {"data", "parts"},
    "burst": {"pieces", "index", "text"},
    "summary": {"summary"},
}


def write_dag(root: Path, epoch: int, meshes: int) -> Path:
    """The fuzz DAG of one epoch: its own name and seed (so every key is new)."""
    lines = [f"name: kf{epoch}", f"seed: {epoch}", "stages_package: tests.engine.stages",
             "meshes:"]
    lines += [f"  - {{id: m{i}, generate: {{n: {i}}}}}" for i in range(meshes)]
    lines += ["stages:",
              "  source: {}",
              "  double: {params: {factor: 3}}",
              "  burst_a: {stage: burst, inputs: {data: double.data}, "
              "params: {files: 12, kib: 8}}",
              "  burst_b: {stage: burst, inputs: {data: burst_a.text}, "
              "params: {files: 6, kib: 16}}",
              "  summary: {inputs: {data: burst_b.text}}"]
    path = root / f"kf{epoch}.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


class Gloss:
    """`gloss run` subprocesses on one store, each in a process group of its own."""

    def __init__(self, root: Path, store: Path, jobs: int):
        self.root, self.store, self.jobs = root, store, jobs
        self.env = {**os.environ, "PYTHONPATH": str(REPO),
                    "GLOSS_SLOT_DIR": str(root / "slots")}  # not the machine's slot table
        self.env.pop("GLOSS_MACHINE_SLOTS", None)
        self._logs: dict[int, object] = {}

    def start(self, dag: Path) -> subprocess.Popen:
        log = open(self.root / "run.log", "w")  # noqa: SIM115 (closed in finish)
        proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.cli", "run", str(dag), "--store", str(self.store),
             "--jobs", str(self.jobs), "-q"], cwd=self.root, env=self.env,
            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self._logs[proc.pid] = log
        return proc

    def finish(self, proc: subprocess.Popen, timeout: float = 120) -> tuple[int, str]:
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:  # hung: killed, and reported as -999
            kill_group(proc)
            proc.wait()
            rc = -999
        wait_group_gone(proc.pid)
        self._logs.pop(proc.pid).close()
        return rc, (self.root / "run.log").read_text()

    def run(self, dag: Path) -> tuple[int, str, float]:
        start = time.monotonic()
        rc, out = self.finish(self.start(dag))
        return rc, out, time.monotonic() - start


def kill_group(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)


def _group_members(pgid: int) -> list[int]:
    """Live (non-zombie) processes of a process group, from /proc."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] not in ("Z", "X"):
            out.append(int(stat.parent.name))
    return out


def wait_group_gone(pgid: int, timeout: float = 10) -> None:
    """Wait until every process of the group is dead: a killed worker's last write is done."""
    deadline = time.monotonic() + timeout
    while _group_members(pgid):
        if time.monotonic() > deadline:
            raise RuntimeError(f"process group {pgid} still alive after SIGKILL")
        time.sleep(0.01)


def _file_digest(path: Path, seen: dict[str, tuple]) -> str:
    """A file's digest, rehashed only when its stat (inode, size, mtime, ctime) changed since
    the last check: a write or a chmod changes the ctime, which no one can set back."""
    st = os.stat(path)
    sig = (st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    hit = seen.get(str(path))
    if hit is None or hit[0] != sig:
        hit = seen[str(path)] = (sig, digest_file(path))
    return hit[1]


def _content_digest(path: Path, seen: dict[str, tuple]) -> str | None:
    if path.is_dir():
        files = []
        for dirpath, dirnames, filenames in os.walk(path):
            dirnames.sort()
            for name in sorted(filenames):
                p = Path(dirpath) / name
                files.append((p.relative_to(path).as_posix(), _file_digest(p, seen)))
        return tree_digest(files)
    return _file_digest(path, seen) if path.is_file() else None


def check_store(store: Store, seen: dict[str, tuple] | None = None) -> dict[str, list[str]]:
    """What is wrong in the store now: {"corrupt": [...], "half_published": [...]}. `seen`
    keeps the digests of output files between checks (the engine's verify rehashes all)."""
    seen = {} if seen is None else seen
    corrupt, half = [], []
    for problem in store.verify():  # every output of every run, and every blob; changes nothing
        (corrupt if problem.what == "corrupted" else half).append(f"verify: {problem}")
    recorded: set[str] = set()
    for key in store.all_manifest_keys():
        manifest = store.read_manifest(key)
        if manifest is None:
            half.append(f"runs/{key[:2]}/{key}.json: unreadable manifest")
            continue
        missing = DECLARED[manifest["stage"]] - set(manifest["outputs"])
        if missing:
            half.append(f"{manifest['instance']}@{manifest['mesh']}: outputs {sorted(missing)} "
                        "not recorded")
        recorded.update(r["digest"] for r in manifest["outputs"].values())
    for state in store.dag_states():
        for node_id, node in state.get("nodes", {}).items():
            if store.read_manifest(node["key"]) is None:
                half.append(f"dags/{state['dag']}.json: {node_id} recorded, its manifest gone")
            for name, record in node["outputs"].items():
                if not store.verify_record(record, discard=False):
                    half.append(f"dags/{state['dag']}.json: {node_id}.{name} recorded, not "
                                "intact in the store")
    for entry in sorted((store.root / "outputs").glob("*/*/*")):
        if entry.name.startswith("."):  # a staging folder or file, not visible as an output
            continue
        digest = _content_digest(entry, seen)
        if digest != entry.parent.name:
            where = half if entry.is_dir() else corrupt
            where.append(f"{entry.relative_to(store.root)}: content does not make its digest")
    views = store.root / "views"
    for link in sorted(views.rglob("*")) if views.is_dir() else []:
        if not link.is_symlink():
            continue
        digest = store.digest_of_path(link)
        if not link.exists() or digest not in recorded:
            half.append(f"{link.relative_to(store.root)}: visible without a manifest")
    return {"corrupt": corrupt, "half_published": half}


def run_digests(store: Store) -> dict[str, dict[str, str]]:
    """Output digests of every run in the store, by key."""
    out = {}
    for key in store.all_manifest_keys():
        manifest = store.read_manifest(key) or {"outputs": {}}
        out[key] = {name: r["digest"] for name, r in manifest["outputs"].items()}
    return out


def state_digests(store: Store, dag: str) -> dict[str, dict[str, str]]:
    nodes = store.read_dag_state(dag)["nodes"]
    return {n: {name: r["digest"] for name, r in node["outputs"].items()}
            for n, node in nodes.items()}


def _view_digests(store: Store, dag: str) -> dict[tuple[str, str, str], str | None]:
    base = store.root / "views" / dag
    return {tuple(link.relative_to(base).parts): store.digest_of_path(link)
            for link in (base.glob("*/*/*") if base.is_dir() else []) if link.is_symlink()}


def interrupt_case(gloss: Gloss, dag: Path, name: str) -> tuple[bool | None, str]:
    """Ctrl-C (SIGINT to the group) once a run has finished; then the DAG run record must hold
    every run whose view appeared. None when the run ended before it could be interrupted."""
    store = Store(gloss.store)
    proc = gloss.start(dag)
    deadline = time.monotonic() + 60
    while not _view_digests(store, name) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    if proc.poll() is not None:
        gloss.finish(proc)
        return None, "finished before the interrupt"
    time.sleep(0.1)  # a little further into the run
    kill_group(proc, signal.SIGINT)
    rc, out = gloss.finish(proc, timeout=60)
    if rc == 0:
        return None, "finished before the interrupt"
    if rc == -999:
        return False, "did not exit within 60 s of SIGINT"
    nodes = store.read_dag_state(name)["nodes"]
    views = _view_digests(store, name)
    missing = [f"{inst}@{mesh}" for (mesh, inst, file), digest in views.items()
               if not any(r["file"].rstrip("/") == file and r["digest"] == digest
                          for r in nodes.get(f"{inst}@{mesh}", {}).get("outputs", {}).values())]
    ok = rc == 130 and "interrupted" in out and bool(nodes) and not missing
    return ok, (f"rc={rc}, {len(nodes)} runs recorded, {len(views)} views"
                + (f", not recorded: {missing}" if missing else ""))


def _landed(folder: Path) -> str | None:
    """Where the kill stopped the `burst` run that left this work folder: in_stage (writing),
    stage_done (all written, publication not visibly begun), publishing (some files already
    moved into the store), unclear (nothing left in it); None for other stages' folders.
    Publication moves pieces/ first, then index.json, then text.txt."""
    pieces = folder / "pieces"
    if not pieces.is_dir():
        return None
    names = {p.name for p in pieces.iterdir()}
    index, text = folder / "index.json", folder / "text.txt"
    written = text.is_file() and text.read_bytes().endswith(b"\n")  # its one line is complete
    if index.is_file():
        try:
            listed = set(json.loads(index.read_text()))
        except ValueError:
            return "in_stage"
        if not listed <= names:
            return "publishing"
        return "stage_done" if written else "in_stage"
    if text.is_file():
        return "publishing"
    return "in_stage" if names else "unclear"


def debris(store: Store, recorded: set[str]) -> dict[str, set[str]]:
    """What killed runs left behind (evidence of where the kills landed): work folders in tmp/
    (killed in a stage or while publishing; a `burst` run's are told apart by what is left in
    them), staging entries in outputs/ (killed while an output folder was being staged),
    outputs no manifest records (killed between publishing and the manifest), and temp files
    of atomic writes elsewhere."""
    out: dict[str, set[str]] = {name: set() for name in (
        "work_folders", "burst_in_stage", "burst_stage_done", "burst_publishing",
        "burst_unclear", "staging", "outputs_before_manifest", "temp_files")}
    tmp = store.root / "tmp"
    for p in tmp.iterdir() if tmp.is_dir() else []:
        if p.is_dir():
            out["work_folders"].add(p.name)
            if (landed := _landed(p)) is not None:
                out[f"burst_{landed}"].add(p.name)
    for entry in (store.root / "outputs").glob("*/*/*"):
        if entry.name.startswith("."):
            out["staging"].add(str(entry.relative_to(store.root)))
        elif entry.parent.name not in recorded:
            out["outputs_before_manifest"].add(entry.parent.name)
    for sub in ("runs", "dags", "cache", "producers", "views", "blobs"):
        for p in (store.root / sub).rglob(".*"):
            out["temp_files"].add(str(p.relative_to(store.root)))
    for p in (store.root / "cache").glob("*.tmp"):
        out["temp_files"].add(str(p.relative_to(store.root)))
    return out


def _recorded(store: Store) -> set[str]:
    return {d for outputs in run_digests(store).values() for d in outputs.values()}


def _stage_done(tmp: Path, before: set[str]) -> bool:
    """Whether a burst run started after `before` was listed has written its last file."""
    try:
        names = set(os.listdir(tmp)) - before
    except FileNotFoundError:
        return False
    for name in names:
        try:
            if (tmp / name / "text.txt").read_bytes().endswith(b"\n"):
                return True
        except OSError:
            continue
    return False


def fuzz(root: Path, kills: int = 100, jobs: int = 2, seed: int = 0, meshes: int = 3,
         aim_share: float = 0.3, log: Callable[[str], None] = print) -> dict:
    """Run the kill fuzz in `root` (an empty folder); return the figures of the JSON line.
    `aim_share` of the kills are aimed at a publication (0-8 ms after a burst run's last
    write), the others land at a random moment of the run."""
    start = time.monotonic()
    rng = random.Random(seed)
    ref = Gloss(root, root / "reference", jobs)
    fuzzed = Gloss(root, root / "store", jobs)
    store = Store(fuzzed.store)
    tmp = store.root / "tmp"

    rc, out, full_s = ref.run(write_dag(root, 0, meshes))
    if rc != 0:
        raise RuntimeError(f"the reference run failed:\n{out}")
    # Kills land between the moment the driver starts scheduling (its import and planning time
    # is the reference's wall time less the run's own seconds) and the end of a whole run.
    run_s = float(re.search(r"seconds=([0-9.]+)", out).group(1))
    first_s = max(0.0, full_s - run_s)
    log(f"reference run of epoch 0: {full_s:.2f} s ({first_s:.2f} s before scheduling); "
        f"kills wait {first_s:.2f}-{full_s:.2f} s")

    totals = {"corrupt": 0, "half_published": 0}
    examples: list[str] = []
    seen: dict[str, set[str]] = {}
    hashed: dict[str, tuple] = {}
    check_s = 0.0
    epoch, epochs, runs, killed_n, finished_first, failed = 0, [0], 0, 0, 0, 0
    sigint, fresh_epoch = None, True
    while killed_n < kills:
        dag = write_dag(root, epoch, meshes)
        if sigint is None and fresh_epoch and killed_n >= kills // 2:
            sigint, note = interrupt_case(fuzzed, dag, f"kf{epoch}")
            log(f"interrupt (SIGINT) in epoch {epoch}: {note}")
        wait_s = rng.uniform(first_s, full_s)
        aim = rng.random() < aim_share  # at a publication: just after a burst run's last write
        delay = rng.uniform(0, 0.008)
        runs, run_epoch = runs + 1, epoch
        before = set(os.listdir(tmp)) if tmp.is_dir() else set()
        t = time.monotonic()
        proc = fuzzed.start(dag)
        if aim:
            while proc.poll() is None and time.monotonic() - t < 2 * full_s:
                if _stage_done(tmp, before):
                    time.sleep(delay)
                    break
                time.sleep(0.0005)
            wait_s = time.monotonic() - t
            kill_group(proc)
        else:
            try:
                proc.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                kill_group(proc)
        rc, out = fuzzed.finish(proc)
        killed = rc == -signal.SIGKILL
        t = time.monotonic()
        found = check_store(store, hashed)
        for what, items in debris(store, _recorded(store)).items():
            seen.setdefault(what, set()).update(items)
        check_s += time.monotonic() - t
        for what, items in found.items():
            totals[what] += len(items)
            examples.extend(f"after kill {killed_n + killed}: {what}: {x}" for x in items[:5])
        fresh_epoch = False
        if killed:
            killed_n += 1
            what = "killed" + (" (aimed at a publication)" if aim else "")
        elif rc == 0:
            finished_first += 1
            epoch += 1
            epochs.append(epoch)
            fresh_epoch = True
            what = "finished before its kill"
        else:
            failed += 1
            examples.append(f"run failed without a kill (rc {rc}): {out[-500:]}")
            what = f"FAILED (rc {rc}) before its kill"
            if failed > 5:
                break
        log(f"run {runs} (epoch {run_epoch}): {what} at {wait_s:.2f} s [kill {killed_n}/"
            f"{kills}]; {len(store.all_manifest_keys())} runs in the store; "
            f"corrupt={totals['corrupt']} half_published={totals['half_published']}")

    if sigint is None:  # no epoch started in the second half: finish this one, interrupt a new
        rc, out, _ = fuzzed.run(write_dag(root, epoch, meshes))
        if rc != 0:
            failed += 1
            examples.append(f"the run finishing epoch {epoch} failed (rc {rc}): {out[-500:]}")
        epoch += 1
        epochs.append(epoch)
        sigint, note = interrupt_case(fuzzed, write_dag(root, epoch, meshes), f"kf{epoch}")
        log(f"interrupt (SIGINT) in epoch {epoch}: {note}")

    # The last epoch's DAG once more, without a kill: it must finish (the earlier epochs
    # finished in a run of their own; their digests are compared below).
    rc, out, _ = fuzzed.run(write_dag(root, epoch, meshes))
    ran = re.search(r"ran=\d+ restored=\d+", out)
    log(f"final run (epoch {epoch}): rc={rc} {ran.group(0) if ran else out[-500:]}")
    if rc != 0:
        failed += 1
        examples.append(f"the final run failed (rc {rc}): {out[-500:]}")
    found = check_store(store)
    for what, items in found.items():
        totals[what] += len(items)
        examples.extend(f"final: {what}: {x}" for x in items[:5])
    tmp_left = sorted(p.name for p in tmp.iterdir()) if tmp.is_dir() else []
    left = debris(store, _recorded(store))

    for e in epochs[1:]:  # the reference store, never killed, runs the same DAGs
        rc, out, _ = ref.run(write_dag(root, e, meshes))
        if rc != 0:
            raise RuntimeError(f"the reference run of epoch {e} failed:\n{out}")
    reference = Store(ref.store)
    match = (failed == 0 and run_digests(store) == run_digests(reference)
             and all(state_digests(store, f"kf{e}") == state_digests(reference, f"kf{e}")
                     for e in epochs))
    if tmp_left:
        examples.append(f"left in tmp/: {tmp_left[:5]}")
    for line in examples[:10]:
        log(line)
    log("what the kills left behind (distinct, over the fuzz): "
        + ", ".join(f"{k}={len(v)}" for k, v in seen.items())
        + f"; left at the end: staging={len(left['staging'])} "
        f"temp_files={sorted(left['temp_files'])}; checks took {check_s:.1f} s")
    return {"kills": killed_n, "corrupt": totals["corrupt"],
            "half_published": totals["half_published"], "final_digests_match": match,
            "tmp_left": len(tmp_left), "sigint_record": sigint, "failed_runs": failed,
            "finished_before_kill": finished_first, "epochs": len(epochs),
            "runs": len(store.all_manifest_keys()),
            "seconds": round(time.monotonic() - start, 1)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kills", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--meshes", type=int, default=3)
    ap.add_argument("--aim", type=float, default=0.3,
                    help="share of kills aimed at a publication (default 0.3)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        result = fuzz(Path(tmp), args.kills, args.jobs, args.seed, args.meshes, args.aim,
                      log=lambda line: print(line, flush=True))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
