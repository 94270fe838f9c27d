# gloss serve on the benchmark's fish (bench/serve.py --dag dags/serve_fish.yaml --mesh fish
# --store STORE): the benchmark's fish runs (its 1000-step fine-tune included, restored from a
# store where bench/quality.py ran; computed otherwise, about 20 minutes on 2 cores) and a brush
# from the test view at the model's patch size.
name: serve_fish
seed: 0
meshes:
  - path: assets/fish/fish.obj
stages:
  prepare_mesh: {params: {texture_size: 512}}
  sample_cameras: {params: {count: 48, resolution: 256}}
  render_controls: {}
  prompts: {params: {count: 48}}
  generate_views: {}
  delight: {}
  backproject: {}
  build_patches: {params: {patch_size: 32, patches_per_view: 64}}
  train: {params: {steps: 1000, lr: 0.0003, eval_every: 250, checkpoint_every: 250}}
  make_brush: {params: {resolution: 32}}
