"""Showing a run: overall and per-stage progress with an ETA, running stages' own progress, and
failures with their logs. `RichDisplay` on a terminal, `PlainDisplay` lines elsewhere (CI logs)."""

from __future__ import annotations

import sys
import time
from collections import defaultdict
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from .plan import Node
    from .runner import Summary


class Display(Protocol):
    def start(self, nodes: list[Node]) -> None: ...

    def node_started(self, node: Node) -> None: ...

    def node_done(self, node: Node) -> None: ...

    def progress(self, running: dict[str, dict | None]) -> None: ...

    def waiting(self, reason: str | None) -> None:
        """Why no further run starts now (e.g. 'waiting for 2 CPU slots: 2 of 2 held by other
        gloss processes (pid 1234)'); None once runs start again."""

    def finish(self, summary: Summary) -> None: ...


class QuietDisplay:
    def start(self, nodes: list[Node]) -> None:
        pass

    def node_started(self, node: Node) -> None:
        pass

    def node_done(self, node: Node) -> None:
        pass

    def progress(self, running: dict[str, dict | None]) -> None:
        pass

    def waiting(self, reason: str | None) -> None:
        pass

    def finish(self, summary: Summary) -> None:
        pass


class _Eta:
    """ETA from the mean seconds of runs executed so far, per stage, over the pending ones; for a
    stage none of whose runs has finished yet, the mean of its runs' `last_seconds` (their last
    runs in this DAG, or in another of the store's, from the store; `Runner._last_seconds`)."""

    def __init__(self, nodes: list[Node], slots: int):
        self.pending: dict[str, int] = defaultdict(int)
        last: dict[str, list[float]] = defaultdict(list)
        for n in nodes:
            self.pending[n.instance.name] += 1
            if n.last_seconds is not None:
                last[n.instance.name].append(n.last_seconds)
        self.seconds: dict[str, list[float]] = defaultdict(list)
        self.last = dict(last)
        self.slots = max(slots, 1)

    def done(self, node: Node) -> None:
        self.pending[node.instance.name] -= 1
        if node.state == "ran":
            self.seconds[node.instance.name].append(node.seconds)

    def eta(self, running: dict[str, dict | None] | None = None) -> tuple[float, bool] | None:
        """(seconds, complete): a running run counts with the time its own progress says it
        has left, every other pending run with its stage's mean so far (or, before any, its
        last runs' in this DAG); complete is False while some pending stage has none of these
        (the estimate is then a lower bound)."""
        total, known, complete, longest = 0.0, False, True, 0.0
        pending = dict(self.pending)
        for node_id, state in (running or {}).items():
            left = _left(state)
            name = node_id.split("@")[0]
            if left is not None and pending.get(name, 0) > 0:
                pending[name] -= 1
                total += left
                longest = max(longest, left)
                known = True
        for name, count in pending.items():
            times = self.seconds.get(name) or self.last.get(name)
            if count and times:
                total += count * sum(times) / len(times)
                known = True
            elif count:
                complete = False
        # the work shared over the slots, but never less than the longest running run's rest
        return (max(total / self.slots, longest), complete) if known else None


def _fmt_eta(eta: tuple[float, bool] | float | None) -> str:
    if eta is None:
        return "ETA ?"
    seconds, complete = eta if isinstance(eta, tuple) else (eta, True)
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    text = f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"
    return f"ETA {text}" if complete else f"ETA >{text}"


def _left(state: dict | None) -> float | None:
    """Seconds a running stage still needs, as its own progress measured them (None until it
    has done some work)."""
    return state.get("left") if state else None


def _inner(state: dict | None) -> str:
    if not state or not state.get("total"):
        return ""
    metrics = " ".join(f"{k}={v:.4g}" for k, v in state.get("metrics", {}).items())
    left = _left(state)
    eta = f"({_fmt_eta(left).removeprefix('ETA ')} left)" if left is not None else ""
    return f"{state.get('desc', '')} {state['done']}/{state['total']} {metrics} {eta}".strip()


def _failure_lines(summary: Summary) -> list[str]:
    lines = []
    for node in summary.failures:
        where = f"stage {node.instance.name!r}" + (f" mesh {node.mesh.id!r}" if node.mesh else "")
        lines.append(f"FAILED {where}: {node.error}\n  log: {node.log}")
    return lines


class PlainDisplay:
    """One line per executed, failed or remote-restored run, a progress line every `every`
    seconds, and why runs wait for CPU slots when they do."""

    def __init__(self, slots: int = 1, every: float = 10.0, stream=None):
        self.stream = stream or sys.stderr
        self.slots, self.every = slots, every

    def start(self, nodes: list[Node]) -> None:
        self.total, self.count = len(nodes), 0
        self.eta = _Eta(nodes, self.slots)
        self.last = time.monotonic()
        self.last_wait = -float("inf")

    def _print(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def node_started(self, node: Node) -> None:
        pass

    def node_done(self, node: Node) -> None:
        self.count += 1
        self.eta.done(node)
        if node.state == "ran":
            self._print(f"[{self.count}/{self.total}] ran {node.id} in {node.seconds:.1f}s")
        elif node.state == "restored" and node.from_remote:
            self._print(f"[{self.count}/{self.total}] restored {node.id} from remote")
        elif node.state == "failed":
            self._print(f"[{self.count}/{self.total}] FAILED {node.id}: {node.error}")

    def progress(self, running: dict[str, dict | None]) -> None:
        if time.monotonic() - self.last < self.every:
            return
        self.last = time.monotonic()
        inner = "; ".join(f"{k} {_inner(v)}".strip() for k, v in running.items())
        self._print(f"[{self.count}/{self.total}] {_fmt_eta(self.eta.eta(running))} running: "
                    f"{inner}")

    def waiting(self, reason: str | None) -> None:
        """The first wait is shown at once, later ones at most every `every` seconds (under
        contention each run may wait: a log line for each would drown the rest)."""
        if reason is not None and time.monotonic() - self.last_wait >= self.every:
            self._print(f"[{self.count}/{self.total}] {reason}")
            self.last_wait = time.monotonic()

    def finish(self, summary: Summary) -> None:
        for line in _failure_lines(summary):
            self._print(line)


class RichDisplay:
    """A live panel: overall bar with ETA, one bar per stage instance, running runs' progress."""

    def __init__(self, slots: int = 1):
        from rich.console import Console

        self.console = Console(stderr=True)
        self.slots = slots

    def start(self, nodes: list[Node]) -> None:
        from rich.live import Live
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        self.eta = _Eta(nodes, self.slots)
        self.reason: str | None = None
        self.bars = Progress(TextColumn("{task.description:<28}"), BarColumn(),
                             MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                             console=self.console)
        counts: dict[str, int] = defaultdict(int)
        for n in nodes:
            counts[n.instance.name] += 1
        self.overall = self.bars.add_task("all", total=len(nodes), info="")
        self.tasks = {name: self.bars.add_task(f"  {name}", total=c, info="")
                      for name, c in counts.items()}
        self.live = Live(self.bars, console=self.console, refresh_per_second=4, transient=False)
        self.live.start()

    def node_started(self, node: Node) -> None:
        self.bars.update(self.tasks[node.instance.name], info=f"running {node.mesh_id}")

    def node_done(self, node: Node) -> None:
        self.eta.done(node)
        self.bars.advance(self.tasks[node.instance.name])
        self.bars.advance(self.overall)
        self._overall_info(self.eta.eta())
        if node.state == "failed":
            self.console.print(f"[red]FAILED[/red] {node.id}: {node.error}")

    def progress(self, running: dict[str, dict | None]) -> None:
        for node_id, state in running.items():
            instance, mesh = node_id.split("@")
            self.bars.update(self.tasks[instance], info=f"{mesh}: {_inner(state)}")
        self._overall_info(self.eta.eta(running))

    def waiting(self, reason: str | None) -> None:
        self.reason = reason
        self._overall_info(self.eta.eta())

    def _overall_info(self, eta: tuple[float, bool] | None) -> None:
        """The overall bar's text: the ETA, and why runs wait, while they do."""
        info = _fmt_eta(eta) + (f"  {self.reason}" if self.reason else "")
        self.bars.update(self.overall, info=info)

    def finish(self, summary: Summary) -> None:
        for task in self.tasks.values():
            self.bars.update(task, info="")
        self.live.stop()
        for line in _failure_lines(summary):
            self.console.print(line)


def make_display(kind: str, slots: int) -> Display:
    if kind == "quiet":
        return QuietDisplay()
    if kind == "rich" or (kind == "auto" and sys.stderr.isatty()):
        return RichDisplay(slots)
    return PlainDisplay(slots)
