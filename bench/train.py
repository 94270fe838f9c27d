"""Benchmark of the GLOSS model's training on this machine (CPU by default, CUDA with --device).

Prints, for the default ModelConfig: seconds per training step and peak memory at batch 8 on
64^2 and 32^2 patches, the cost of one batch multi-attention layer (forward + backward) versus
batch size, the inference time of a 16-patch batch (20 sampler steps), and the validation loss after
`--val-steps` training steps. The last line is one JSON object with at least
`cpu_s_per_step_b8_64`, `cpu_s_per_step_b8_32`, `peak_mb_b8_64` and `val_loss_at_500`.

The timing batches are synthetic (`synthetic_source`: procedural bumpy patches whose albedo
follows the geometry). The validation loss is measured on the smoke mesh's real patches: the
script runs dags/smoke.yaml up to build_patches in a temporary store (or reads `--patches
FOLDER`, a patch_shards folder) and trains a fresh default-config model on its train split,
validating on its eval split.

Peak memory on the CPU is the growth of the process's peak resident set over its size before
the run (the 64^2 run goes first, so its figure is not hidden by an earlier peak); on CUDA it is
torch.cuda.max_memory_allocated.

    python bench/train.py                  # full run (~5 min on 2 cores, most of it val-steps)
    python bench/train.py --val-steps 50   # quick look
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from collections.abc import Callable
from pathlib import Path

import torch

from stages.dataset.shards import PatchShards
from stages.model.attention import BatchMultiAttention
from stages.model.batch import PatchBatch, make_conditions
from stages.model.config import ModelConfig
from stages.model.ema import EMA
from stages.model.objective import make_objective
from stages.model.sampler import sample
from stages.model.training import (
    TrainSettings,
    build_model,
    make_optimizer,
    step_generator,
    training_step,
    validate,
)

BatchSource = Callable[[torch.Generator], PatchBatch]
"""Draws one training batch from the step's generator (the batch is then f(seed, step))."""


def synthetic_source(batch_size: int, size: int, device: str = "cpu") -> BatchSource:
    """Procedural patches of a bumpy surface: albedo = a two-colour palette per batch ("view"),
    switched by the sign of the surface's slope plus fine stripes along the bumps; circular
    coverage, a random known half-plane, a 64^2 reference view of the palette."""

    def draw(g: torch.Generator) -> PatchBatch:
        lin = torch.linspace(-1, 1, size)
        ys, xs = torch.meshgrid(lin, lin, indexing="ij")
        b = batch_size
        freq = 2.0 + 5.0 * torch.rand(b, 1, 1, generator=g)
        phase = 6.28 * torch.rand(b, 2, 1, 1, generator=g)
        height = 0.2 * torch.sin(freq * xs + phase[:, 0]) * torch.cos(freq * ys + phase[:, 1])
        gy, gx = torch.gradient(height, dim=(1, 2))
        normals = torch.stack([-gx, -gy, torch.full_like(gx, 2.0 / size)], dim=1)
        normals = normals / normals.norm(dim=1, keepdim=True)
        scale = 0.05 + 0.25 * torch.rand(b, 1, 1, generator=g)  # patch extent, world units
        positions = torch.stack([xs * scale, ys * scale, height * scale], dim=1)
        palette = torch.rand(2, 3, generator=g)
        slope = (normals[:, 0] > 0).float()[:, None]  # (B, 1, H, W)
        stripes = 0.15 * torch.sin(3 * freq[:, None] * (xs + ys)).clamp(min=0)
        albedo = palette[0, :, None, None] * (1 - slope) + palette[1, :, None, None] * slope
        albedo = (albedo + stripes).clamp(0, 1)
        coverage = ((xs**2 + ys**2) < 0.95).float().expand(b, 1, -1, -1).contiguous()
        angle = 6.28 * torch.rand(b, 1, 1, generator=g)
        offset = -0.3 + 1.2 * torch.rand(b, 1, 1, generator=g)
        known = coverage * ((xs * angle.cos() + ys * angle.sin()) < offset)[:, None].float()
        reference = palette[torch.randint(0, 2, (64, 64), generator=g)].permute(2, 0, 1)
        return PatchBatch(
            albedo=albedo * coverage,
            known=known,
            coverage=coverage,
            normals=normals * coverage,
            positions=positions * coverage,
            reference=reference,
        ).to(device)

    return draw


def seconds_per_step(
    config: ModelConfig, batch_size: int, size: int, steps: int, warmup: int, device: str
) -> tuple[float, float]:
    """Median seconds per training step and peak memory in MB (see the module docstring)."""
    rss_before = _rss_mb()
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    torch.manual_seed(0)
    model = build_model(config).to(device)
    settings = TrainSettings()
    optimizer, ema = make_optimizer(model, settings), EMA(model, settings.ema_decay)
    objective = make_objective("posterior_flow")
    source = synthetic_source(batch_size, size, device)
    times = []
    for step in range(warmup + steps):
        g = step_generator(0, step)
        batch = source(g)
        _sync(device)
        start = time.perf_counter()
        training_step(model, optimizer, ema, batch, objective, g, settings)
        _sync(device)
        times.append(time.perf_counter() - start)
    if device == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = _peak_rss_mb() - rss_before
    return sorted(times[warmup:])[steps // 2], peak


def attention_costs(
    channels: int, side: int, batch_sizes: list[int], device: str, repeats: int = 3
) -> list[dict[str, float]]:
    """Milliseconds of one attention layer (forward + backward) at side x side tokens per patch,
    for whole-batch, per-patch and groups-of-8 attention."""
    rows = []
    for b in batch_sizes:
        row: dict[str, float] = {"batch": b, "tokens": b * side * side}
        for name, group in (("batch_ms", 0), ("per_patch_ms", 1), ("group8_ms", 8)):
            torch.manual_seed(0)
            layer = BatchMultiAttention(channels, heads=4, group_size=group).to(device)
            x = torch.randn(b, channels, side, side, device=device, requires_grad=True)
            times = []
            for _ in range(repeats + 1):
                _sync(device)
                start = time.perf_counter()
                layer(x).square().mean().backward()
                _sync(device)
                times.append(time.perf_counter() - start)
            row[name] = 1000 * min(times[1:])
        rows.append(row)
    return rows


def ddim_seconds(config: ModelConfig, batch_size: int, size: int, steps: int, device: str) -> float:
    """Seconds for one DDIM run of `steps` steps over half targets, half references."""
    torch.manual_seed(0)
    model = build_model(config).to(device).eval()
    batch = synthetic_source(batch_size, size, device)(torch.Generator().manual_seed(0))
    targets = torch.arange(batch_size) < batch_size // 2
    full = PatchBatch(**{**batch.__dict__, "known": batch.coverage})  # every covered pixel known
    # targets start empty, references are given fully known
    keep = torch.where(targets[:, None, None, None].to(device), 0.0, batch.coverage)
    conditions = make_conditions(full, keep)
    _sync(device)
    start = time.perf_counter()
    sample(
        model, conditions, make_objective("diffusion"), torch.Generator().manual_seed(0),
        steps=steps, targets=targets,
    )  # fmt: skip
    _sync(device)
    return time.perf_counter() - start


def val_loss_after(
    steps: int,
    source: BatchSource,
    eval_batches: list[PatchBatch],
    config: ModelConfig,
    settings: TrainSettings,
    seed: int = 0,
    device: str = "cpu",
) -> dict[str, float]:
    """Train a fresh model for `steps` steps on batches from `source`, then the validation
    target loss of the raw and EMA weights on `eval_batches` (also at step 0, for scale)."""
    torch.manual_seed(seed)
    model = build_model(config).to(device)
    optimizer, ema = make_optimizer(model, settings), EMA(model, settings.ema_decay)
    objective = make_objective("posterior_flow")
    initial = validate(model, eval_batches, objective, settings)["target_loss"]
    start = time.perf_counter()
    for step in range(steps):
        g = step_generator(seed, step)
        logs = training_step(model, optimizer, ema, source(g), objective, g, settings)
        if (step + 1) % 100 == 0:
            rate = (step + 1) / (time.perf_counter() - start)
            print(f"  step {step + 1}/{steps}: loss {logs['loss']:.4f}, {rate:.2f} steps/s")
    seconds = time.perf_counter() - start
    raw = validate(model, eval_batches, objective, settings)["target_loss"]
    with ema.applied(model):
        averaged = validate(model, eval_batches, objective, settings)["target_loss"]
    return {"initial": initial, "raw": raw, "ema": averaged, "train_s": seconds}


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--steps", type=int, default=6, help="timed steps per configuration")
    parser.add_argument("--val-steps", type=int, default=500, help="training steps before val")
    parser.add_argument("--patches", default=None, help="patch_shards folder for the val run "
                        "(default: build the smoke DAG's in a temporary store)")
    args = parser.parse_args(argv)
    device, config = args.device, ModelConfig()
    prefix = "cpu" if device == "cpu" else device
    print(f"device {device}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"default config: channels {config.channels}, attention levels {config.attention_levels}")
    params = sum(p.numel() for p in build_model(config).parameters())
    print(f"parameters: {params / 1e6:.2f} M")

    s64, peak64 = seconds_per_step(config, 8, 64, args.steps, 2, device)
    print(f"train step, batch 8, 64^2: {s64:.3f} s ({1 / s64:.2f} steps/s), peak {peak64:.0f} MB")
    s32, peak32 = seconds_per_step(config, 8, 32, args.steps, 2, device)
    print(f"train step, batch 8, 32^2: {s32:.3f} s ({1 / s32:.2f} steps/s), peak {peak32:.0f} MB")

    print("attention layer at 16^2 tokens/patch, 96 channels, forward + backward:")
    rows = attention_costs(96, 16, [1, 2, 4, 8, 16, 32], device)
    for row in rows:
        print(
            f"  B={row['batch']:>3} tokens={row['tokens']:>6}: batch {row['batch_ms']:8.1f} ms  "
            f"per-patch {row['per_patch_ms']:7.1f} ms  groups of 8 {row['group8_ms']:7.1f} ms"
        )
    ddim = ddim_seconds(config, 16, 64, 20, device)
    print(f"DDIM 20 steps, 8 targets + 8 references, 64^2: {ddim:.2f} s")

    shards = PatchShards(args.patches or _smoke_patches())
    size = shards.patch_size
    eval_batches = [shards.batch("eval", 1, i, 8).to(device) for i in range(4)]

    def smoke_source(g: torch.Generator) -> PatchBatch:
        step = int(torch.randint(0, 2**31 - 1, (1,), generator=g))
        return shards.batch("train", 0, step, 8).to(device)

    val = val_loss_after(args.val_steps, smoke_source, eval_batches,
                         ModelConfig(patch_size=size), TrainSettings(), device=device)
    print(
        f"val target loss after {args.val_steps} steps (batch 8, {size}^2, smoke patches): "
        f"raw {val['raw']:.4f}, EMA {val['ema']:.4f} (step 0: {val['initial']:.4f}; "
        f"{val['train_s']:.0f} s of training)"
    )
    result = {
        f"{prefix}_s_per_step_b8_64": round(s64, 4),
        f"{prefix}_s_per_step_b8_32": round(s32, 4),
        "peak_mb_b8_64": round(peak64, 1),
        "peak_mb_b8_32": round(peak32, 1),
        f"val_loss_at_{args.val_steps}": round(val["raw"], 5),
        f"val_loss_ema_at_{args.val_steps}": round(val["ema"], 5),
        "val_loss_at_0": round(val["initial"], 5),
        "val_batches": "smoke mesh patches (eval split)",
        f"{prefix}_s_ddim20_b16_64": round(ddim, 3),
        "attention_ms_by_batch": {str(r["batch"]): round(r["batch_ms"], 2) for r in rows},
        "attention_per_patch_ms_by_batch": {
            str(r["batch"]): round(r["per_patch_ms"], 2) for r in rows
        },
    }
    print(json.dumps(result))
    return result


def _smoke_patches() -> Path:
    """Run dags/smoke.yaml up to build_patches in a temporary store; its patch_shards folder."""
    import subprocess
    import sys
    import tempfile

    repo = Path(__file__).resolve().parents[1]
    store = Path(tempfile.mkdtemp(prefix="gloss-bench-train-"))
    subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(repo / "dags/smoke.yaml"),
                    "build_patches", "--store", str(store), "-q"], check=True, cwd=repo)
    return store / "views" / "smoke" / "urchin" / "build_patches" / "patch_shards"


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def _rss_mb() -> float:
    """Current resident set size of this process in MB (Linux /proc)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def _peak_rss_mb() -> float:
    """Peak resident set size of this process so far in MB (ru_maxrss is in KB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


if __name__ == "__main__":
    main()
