# The quick quality benchmark (`python bench/quality.py --quick`, about 15 minutes on 2 CPU
# cores): two of the benchmark's meshes with the benchmark's settings, each model fine-tuned
# from the shipped base for a few hundred steps, no ablations. For iterating on levers; the
# claims come from dags/benchmark.yaml.
name: quick
seed: 0
keep_going: true
meshes:
  - {id: urchin, generate: {shape: urchin, seed: 1}}
  - {id: cylinder, generate: {shape: scaled_cylinder, seed: 3}}
stages:
  prepare_mesh: {params: {texture_size: 512}}
  sample_cameras: {params: {count: 48, resolution: 256}}
  render_controls: {}
  prompts: {params: {count: 48}}
  generate_views: {}
  delight: {}
  backproject: {}
  build_patches: {params: {patch_size: 32, patches_per_view: 64}}
  train: {params: {steps: 500, lr: 0.0003, eval_every: 250, checkpoint_every: 250}}
  complete: {}
  evaluate: {}
