# The quality benchmark (bench/quality.py runs it and prints the table): three procedural meshes
# with strong geometric self-similarity and the bundled fish, each trained for a few thousand
# CPU steps and completed from one test view, evaluated against UV-space baselines; the two model
# ablations (no geometry conditioning, per-patch attention) on the urchin. About an hour on 2
# CPU cores.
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
  train:    # lr above the paper's 1e-4: a from-scratch model gets only a few thousand CPU steps
    params: &train {steps: 3000, lr: 0.0005, channels: [32, 64, 96], attention_resolutions: [8],
                    eval_every: 500, checkpoint_every: 250}
  train_no_geometry: {stage: train, params: {<<: *train, geometry: false}, meshes: [urchin]}
  train_per_patch: {stage: train, params: {<<: *train, attention: per_patch}, meshes: [urchin]}
  complete: {}
  complete_no_geometry:
    stage: complete
    inputs: {model: train_no_geometry.model}
    meshes: [urchin]
  complete_per_patch:
    stage: complete
    inputs: {model: train_per_patch.model}
    meshes: [urchin]
  evaluate: {}
  export: {}
