# The main job (`make demo`) and CI's end-to-end check: a small procedural urchin from nothing
# to a completed, evaluated and exported texture, with smoke-sized settings (256^2 texture,
# 24 views at 128 px, 32 px patches, a short CPU training, one test view).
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
  train:   # lr above the paper's 1e-4: a from-scratch model gets only 1000 CPU steps here
    params: {steps: 1000, lr: 0.001, channels: [32, 64, 96], attention_resolutions: [8],
             eval_every: 250, checkpoint_every: 250, eval_batches: 2}
  complete: {}
  evaluate: {params: {patches: 24, patch_resolution: 128, turntable_frames: 12}}
  export: {}
