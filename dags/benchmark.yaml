# The quality benchmark (bench/quality.py runs it and prints the tables and the verdict): three
# procedural meshes with strong geometric self-similarity and the bundled fish, each a
# 1000-step fine-tune of the shipped base model, completed from one test view and evaluated
# against the baselines (UV-space Telea, FSR, nearest texel; mean colour; geometry_nn;
# surface_knn; surface_kriging); the two model ablations (no geometry conditioning, per-patch attention), each
# fine-tuned from its own base, on the urchin and the cylinder. 44-65 minutes on 2 CPU cores.
name: benchmark
seed: 0
keep_going: true
meshes:
  - {id: urchin, generate: {shape: urchin, seed: 1}}
  - {id: torus, generate: {shape: creased_torus, seed: 2}}
  - {id: cylinder, generate: {shape: scaled_cylinder, seed: 3}}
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
  train:    # fine-tunes of the shipped base models (each ablation has its own base)
    params: &train {steps: 1000, lr: 0.0003, eval_every: 250, checkpoint_every: 250}
  train_no_geometry:
    {stage: train, params: {<<: *train, geometry: false}, meshes: [urchin, cylinder]}
  train_per_patch:
    {stage: train, params: {<<: *train, attention: per_patch}, meshes: [urchin, cylinder]}
  complete: {}
  complete_no_geometry:
    stage: complete
    inputs: {model: train_no_geometry.model}
    meshes: [urchin, cylinder]
  complete_per_patch:
    stage: complete
    inputs: {model: train_per_patch.model}
    meshes: [urchin, cylinder]
  evaluate: {}
  export: {}
