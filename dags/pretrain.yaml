# The shipped base models (`make base-model`: this DAG, then scripts/ship_base_model.py): G_M
# pretrained over twelve generated meshes, every procedural shape with three seeds and shape
# parameters that no benchmark, demo or asset mesh uses (tests/stages/test_pretrain.py checks),
# each with 64 generated appearances at 128 px, so the base has seen ~650 training appearances.
# The two ablations get bases of their own, pretrained the same way, so that every model of the
# benchmark is a fine-tune of a base with its own setting.
name: pretrain
seed: 0
meshes:
  - {id: sphere_a, generate: {shape: bumpy_sphere, seed: 11, bumps: 30, height: 0.08}}
  - {id: sphere_b, generate: {shape: bumpy_sphere, seed: 12, bumps: 60, height: 0.12}}
  - {id: sphere_c, generate: {shape: bumpy_sphere, seed: 13, bumps: 90, height: 0.15}}
  - {id: urchin_a, generate: {shape: urchin, seed: 11, spines: 32, length: 0.3}}
  - {id: urchin_b, generate: {shape: urchin, seed: 12, spines: 64, length: 0.5}}
  - {id: urchin_c, generate: {shape: urchin, seed: 13, spines: 96, length: 0.35, width: 0.1}}
  - {id: torus_a, generate: {shape: creased_torus, seed: 11, creases: 4, depth: 0.2}}
  - {id: torus_b, generate: {shape: creased_torus, seed: 12, creases: 8, depth: 0.3}}
  - {id: torus_c, generate: {shape: creased_torus, seed: 13, creases: 10, depth: 0.15}}
  - {id: cylinder_a, generate: {shape: scaled_cylinder, seed: 11, rows: 6, per_row: 10}}
  - {id: cylinder_b, generate: {shape: scaled_cylinder, seed: 12, rows: 8, per_row: 12}}
  - {id: cylinder_c, generate: {shape: scaled_cylinder, seed: 13, rows: 12, per_row: 18}}
stages:
  prepare_mesh: {params: {texture_size: 256}}
  sample_cameras: {params: {count: 72, resolution: 128, test_fraction: 0.0}}
  render_controls: {}
  prompts: {params: {count: 72}}
  generate_views: {}
  delight: {}
  backproject: {}
  build_patches: {params: {patch_size: 32, patches_per_view: 48}}
  pretrain:
    params: &pretrain {steps: 4000, lr: 0.001, eval_every: 500, checkpoint_every: 250}
  pretrain_no_geometry: {stage: pretrain, params: {<<: *pretrain, geometry: false}}
  pretrain_per_patch: {stage: pretrain, params: {<<: *pretrain, attention: per_patch}}
