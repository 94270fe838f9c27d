# Batch production: every mesh file the glob finds (here the bundled spot and fish; point the
# glob at your own folder), through data generation, training, completion and export. A failed
# mesh never stops the others (keep_going); the summary lists failures with their logs.
#   gloss run dags/batch.yaml --jobs 2                       # this machine
#   gloss run dags/batch.yaml --executor ray --ray-address HEAD:6379 --store /shared/artifacts
name: batch
seed: 0
keep_going: true
meshes:
  - glob: "assets/*/*.obj"
stages:
  prepare_mesh: {params: {texture_size: 512}}
  sample_cameras: {params: {count: 24, resolution: 256}}
  render_controls: {}
  prompts: {params: {count: 24}}
  generate_views: {}
  delight: {}
  backproject: {}
  build_patches: {params: {patch_size: 32, patches_per_view: 64}}
  train:
    params: {steps: 3000, lr: 0.0005, channels: [32, 64, 96], attention_resolutions: [8],
             eval_every: 500, checkpoint_every: 250}
  complete: {}
  export: {}
