# The main job (`make demo`) and CI's end-to-end check: a small procedural urchin from nothing
# to a completed, evaluated and exported texture, with smoke-sized settings (256^2 texture,
# 24 views at 128 px, 32 px patches, a 150-step fine-tune of the shipped base model, one test
# view), and a brush from the first view for `gloss fill` and `gloss serve`.
name: smoke
seed: 0
meshes:
  - id: urchin
    generate: {shape: urchin, seed: 1}
stages:
  prepare_mesh: {params: {texture_size: 256}}
  sample_cameras: {params: {count: 24, resolution: 128}}
  render_controls: {}
  prompts: {params: {subject: sea urchin shell, count: 24}}
  generate_views: {}
  delight: {}
  backproject: {}
  build_patches: {params: {patch_size: 32, patches_per_view: 32}}
  train:   # a short fine-tune of the shipped base model (stages/model/base/)
    params: {steps: 150, lr: 0.0003, eval_every: 50, checkpoint_every: 50, eval_batches: 2}
  complete: {}
  make_brush: {params: {resolution: 32}}   # the brush of `gloss fill` and `gloss serve`
  evaluate: {params: {patches: 24, patch_resolution: 128, turntable_frames: 12}}
  export: {}
