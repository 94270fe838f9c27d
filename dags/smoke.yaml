# The tiny pipeline CI and `make demo` run: a small procedural urchin from nothing to an
# exported asset, with smoke-sized settings.
name: smoke
seed: 0
meshes:
  - id: urchin
    generate: {shape: urchin, seed: 1}
stages:
  prepare_mesh: {params: {texture_size: 256}}
  sample_cameras: {params: {count: 8, resolution: 128}}
  render_controls: {}
  prompts: {params: {subject: sea urchin shell, count: 8}}
  generate_views: {}
  delight: {}
  backproject: {}
  build_patches: {params: {patches_per_view: 16}}
  train: {params: {steps: 60, eval_every: 30, checkpoint_every: 30, eval_batches: 2}}
  export: {}
