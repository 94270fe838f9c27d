"""Pretrain a base model for `train` to fine-tune: G_M over the patch shards of many meshes.

The paper fine-tunes a pretrained backbone per mesh; here the backbone is the small pixel UNet,
pretrained by this stage on every mesh of `dags/pretrain.yaml` (procedural shapes with seeds and
parameters no benchmark, demo or asset mesh uses, each with many generated appearances), so a
per-mesh fine-tune starts from a model that already reads colour from the batch by geometry.
The loop is `train`'s (`stages.train.fit_model`): each step draws one view of one mesh, so a
batch never mixes meshes or views, with the same colour augmentation, objective and
checkpoints. Outputs: `model/` (the `train.model` format; `scripts/ship_base_model.py` stores it
as the shipped base, fp16) and `report/`.
"""

from __future__ import annotations

from pipeline import Context, Resources, stage
from stages.train import TrainingParams, fit_model


@stage(
    inputs={"patch_shards": "build_patches.patch_shards"},
    outputs={"model": "model/", "report": "report/"},
    params=TrainingParams,
    scope="all_meshes",
    resources=Resources(cpus=2),
)
def pretrain(ctx: Context[TrainingParams]) -> None:
    from stages.dataset.shards import ShardSet

    shards = ShardSet(ctx.inputs["patch_shards"])
    ctx.log.info("%d meshes, %d training views", len(shards.meshes), len(shards.views("train")))
    fit_model(ctx, shards, base=None)
