"""Which method is best on each metric, and the one-line verdict a report opens with.

Plain functions over `{method: {metric: value}}` tables (the `methods` of an evaluate
metrics.json, where an infinite PSNR is written "inf"). A missing, None or NaN value takes no
part; methods within `tolerance` (1e-6: float noise, far below any visible difference) of the
best share it; a metric on which every method ties names no winner (it tells the methods
nothing apart, as known_error does when every method keeps the known texels: about 2e-8 each
on the smoke run).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

# +1: higher is better, -1: lower is better
BETTER = {"swd": -1, "swd_gt": -1, "ssim_unseen": 1, "psnr_unseen": 1, "ssim_opposite": 1,
          "psnr_opposite": 1, "known_error": -1, "lpips": -1, "fid": -1, "cmmd": -1,
          "dreamsim": -1}


def best_methods(methods: Mapping[str, Mapping[str, object]], better: Mapping[str, int],
                 tolerance: float = 1e-6) -> dict[str, list[str]]:
    """The best method(s) on each metric of `better` that at least two methods have values for
    and on which they do not all tie; in the order of `methods`."""
    for metric, sign in better.items():
        if sign not in (1, -1):
            raise ValueError(f"better[{metric!r}] is {sign!r}: use 1 (higher is better) or -1")
    best = {}
    for metric, sign in better.items():
        scores = {name: sign * value for name, m in methods.items()
                  if (value := _number(m.get(metric))) is not None}
        if len(scores) < 2:
            continue
        top = max(scores.values())
        winners = [name for name, score in scores.items() if score >= top - tolerance]
        if len(winners) < len(scores):
            best[metric] = winners
    return best


def verdict(methods: Mapping[str, Mapping[str, object]], better: Mapping[str, int],
            subject: str = "gloss") -> str:
    """One line: on how many metrics `subject` is best, and which method is best most often."""
    best = best_methods(methods, better)
    if not best:
        return "No metric tells the methods apart."
    wins = {name: sum(name in winners for winners in best.values()) for name in methods}
    top = max(wins.values())
    leaders = [name for name, count in wins.items() if count == top]
    ours = [metric for metric, winners in best.items() if subject in winners]
    line = f"{subject} is best on {len(ours)} of {len(best)} metrics"
    line += f" ({', '.join(ours)})." if ours else "."
    if subject not in leaders or len(leaders) > 1:
        line += (f" Best most often: {' and '.join(leaders)} ({top} of {len(best)}).")
    return line


def _number(value: object) -> float | None:
    """A metric value as a float (JSON's "inf" / "-inf" included); None for anything else and
    for NaN."""
    if isinstance(value, str) and value in ("inf", "-inf"):
        return float(value)
    if isinstance(value, int | float) and not isinstance(value, bool) and not math.isnan(value):
        return float(value)
    return None
