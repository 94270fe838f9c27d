"""bench/seeds.py's reading of the seed replicates: per-seed pairs, the paired difference, its
standard error and the seeds on which the ablation is worse, per metric's direction."""

import json

import pytest

from bench.seeds import plot, read_runs, summarise


def _write(views, mesh, seed, gloss, per_patch):
    folder = views / mesh / f"evaluate_s{seed}"
    folder.mkdir(parents=True)
    methods = {"gloss": dict(zip(("psnr_unseen", "ssim_unseen", "swd"), gloss, strict=True)),
               "gloss_per_patch_attention": dict(zip(("psnr_unseen", "ssim_unseen", "swd"),
                                                     per_patch, strict=True)),
               "telea": {"psnr_unseen": 1.0, "ssim_unseen": 0.1, "swd": 0.9}}
    (folder / "metrics.json").write_text(json.dumps({"methods": methods}))


def test_the_paired_difference_its_error_and_the_ablations_losses_follow_each_metrics_sense(
        tmp_path):
    views = tmp_path / "views" / "seeds"
    _write(views, "urchin", 0, (15.0, 0.30, 0.20), (15.2, 0.31, 0.25))  # better PSNR, worse swd
    _write(views, "urchin", 1, (15.1, 0.32, 0.20), (14.9, 0.30, 0.21))  # worse on all
    _write(views, "urchin", 2, (15.3, 0.31, 0.22), (15.0, 0.30, 0.20))  # worse PSNR, better swd
    _write(views, "cylinder", 3, (20.0, 0.7, 0.17), (19.9, 0.7, 0.18))
    runs = read_runs(views)
    assert sorted(runs) == ["cylinder", "urchin"] and sorted(runs["urchin"]) == [0, 1, 2]
    s = summarise(runs["urchin"])
    assert s["seeds"] == 3
    assert s["gloss"]["psnr_unseen"] == pytest.approx(15.4 / 3 + 10)
    diffs = [0.2, -0.2, -0.3]
    assert s["difference"]["psnr_unseen"] == pytest.approx(sum(diffs) / 3)
    mean = sum(diffs) / 3
    sd = (sum((d - mean) ** 2 for d in diffs) / 2) ** 0.5
    assert s["standard_error"]["psnr_unseen"] == pytest.approx(sd / 3 ** 0.5)
    # worse: lower PSNR / SSIM, higher swd
    assert s["ablation_worse"] == {"psnr_unseen": 2, "ssim_unseen": 2, "swd": 2}
    one = summarise(runs["cylinder"])
    assert one["standard_error"]["swd"] is None and one["ablation_worse"]["swd"] == 1
    figure = plot(runs, tmp_path / "seeds.png")
    assert figure.stat().st_size > 10_000
