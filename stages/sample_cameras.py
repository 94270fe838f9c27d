"""Sample the global cameras around a mesh, and split their views into train / eval / test.

The working mesh fills the unit cube, so the cameras depend only on their settings and the seed:
evenly spread over an elevation band (Fibonacci lattice, random azimuth), looking at the origin
from the distance that frames the cube. The split is decided here, once, so build_patches,
complete and evaluate all read the same one (paper: 450 / 50 / 50 of 550 views).
"""

from __future__ import annotations

from pydantic import Field, model_validator

from pipeline import Context, Params, stage


class SampleCamerasParams(Params):
    count: int = Field(16, ge=3, description="number of global cameras (paper: 550)")
    elevation_deg: tuple[float, float] = Field(
        (-30.0, 70.0), description="elevation band above the XZ plane, degrees (low, high)")
    fov_deg: float = Field(40.0, gt=1.0, lt=120.0, description="vertical field of view, degrees")
    resolution: int = Field(512, ge=16, le=4096, description="image side in pixels (paper: 512)")
    eval_fraction: float = Field(0.09, ge=0.0, lt=0.5, description="share of views for eval")
    test_fraction: float = Field(0.09, ge=0.0, lt=0.5, description="share of views for test")

    @model_validator(mode="after")
    def _check(self) -> SampleCamerasParams:
        low, high = self.elevation_deg
        if not -90.0 < low <= high < 90.0:
            raise ValueError(f"elevation_deg must satisfy -90 < low <= high < 90, got "
                             f"{self.elevation_deg}")
        return self


@stage(
    outputs={"cameras": "cameras.json", "split": "split.json"},
    params=SampleCamerasParams,
)
def sample_cameras(ctx: Context[SampleCamerasParams]) -> None:
    import math

    from stages.geometry.sampling import sample_global_cameras
    from stages.io.artifacts import view_id, write_cameras, write_json

    p = ctx.params
    # 1. Cameras, evenly over the elevation band.
    cameras = sample_global_cameras(
        p.count, ctx.rng, elevation_range=tuple(math.radians(e) for e in p.elevation_deg),
        fov_y=math.radians(p.fov_deg), resolution=p.resolution)
    ids = [view_id(i) for i in range(p.count)]
    write_cameras(ctx.outputs["cameras"], dict(zip(ids, cameras, strict=True)))

    # 2. The split: at least one eval and one test view whenever the fractions ask for any.
    n_eval = max(1, round(p.count * p.eval_fraction)) if p.eval_fraction else 0
    n_test = max(1, round(p.count * p.test_fraction)) if p.test_fraction else 0
    if p.count - n_eval - n_test < 1:
        raise ValueError(f"{p.count} views leave no training view after {n_eval} eval and "
                         f"{n_test} test views: raise count or lower the fractions")
    order = [ids[i] for i in ctx.rng.permutation(p.count)]
    split = {"test": sorted(order[:n_test]), "eval": sorted(order[n_test:n_test + n_eval]),
             "train": sorted(order[n_test + n_eval:])}
    write_json(ctx.outputs["split"], split)
    ctx.log.info("%d cameras: %d train, %d eval, %d test", p.count, len(split["train"]),
                 n_eval, n_test)
