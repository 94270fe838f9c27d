"""bench/quality.py's verdict: which targets hold, by how much, named per mesh and ablation."""

from bench.quality import verdict


def _row(swd: float, ssim: float, psnr: float) -> dict:
    return {"swd": swd, "ssim_unseen": ssim, "psnr_unseen": psnr}


def test_verdict_names_each_target_and_the_ablation_gaps():
    per_mesh = {
        "urchin": {"gloss": _row(0.30, 0.40, 15.0), "telea": _row(0.20, 0.30, 13.0),
                   "mean_colour": _row(0.70, 0.35, 14.5),
                   "gloss_no_geometry": _row(0.50, 0.30, 14.0)},
        "torus": {"gloss": _row(0.25, 0.60, 14.0), "telea": _row(0.24, 0.62, 12.0),
                  "mean_colour": _row(0.60, 0.65, 14.2)},
    }
    summary = {m: {k: sum(per_mesh[mesh][m][k] for mesh in per_mesh if m in per_mesh[mesh])
                   / sum(m in per_mesh[mesh] for mesh in per_mesh) for k in ("swd", "ssim_unseen",
                                                                             "psnr_unseen")}
               for m in ("gloss", "telea", "mean_colour", "gloss_no_geometry")}
    lines = verdict(per_mesh, summary, {"urchin": 0.22, "torus": 0.25})
    assert lines.pop(0) == ("swd: gloss 0.2750 vs best baseline telea 0.2200: gloss not best "
                            "(+0.0550)")
    # a perfect completion's swd (the mean of the two truths'), and which methods score below it
    assert lines.pop(0) == ("swd of the ground truth itself: 0.2350 (mean); below it: "
                            "telea 0.2200")
    assert lines[0] == ("ssim_unseen: gloss 0.5000 vs best baseline mean_colour 0.5000: "
                        "gloss not best (+0.0000)")
    assert lines[1] == ("psnr_unseen: gloss 14.5000 vs best baseline mean_colour 14.3500: "
                        "gloss best (+0.1500)")
    assert lines[2] == ("psnr_unseen margin over the best baseline (mean_colour): +0.15 dB "
                        "(target +1.00)")
    # urchin: 0.40 >= Telea's 0.30; torus: 0.60 < Telea's 0.62 (mean_colour is not UV-space)
    assert lines[3] == "ssim_unseen not below the best UV-space baseline on 1 of 2 meshes " \
                       "(target: 3 of 4)"
    assert lines[4] == ("gloss_no_geometry on urchin: worse than gloss on 2 of 2 "
                        "(psnr_unseen -1.00 dB, swd +0.200)")
    assert len(lines) == 5  # the ablation ran on the urchin only
    # without the truths' swd there is no such line
    assert not any("ground truth" in line for line in verdict(per_mesh, summary))
