# What more compute buys (bench/steps.py runs it and plots docs/quality_vs_steps.png): the
# benchmark's urchin, the full model and both ablations fine-tuned from their shipped bases for
# 250, 1000, 3000 and 6000 steps in all (each point continues the previous one's model with a
# fresh optimizer), each completed from the test view and evaluated; the baselines once. About
# 95 minutes on 2 cores with the data restored from the benchmark's store.
name: steps
seed: 0
keep_going: true
meshes:
  - {id: urchin, generate: {shape: urchin, seed: 1}}
stages:
  prepare_mesh: {params: {texture_size: 512}}
  sample_cameras: {params: {count: 48, resolution: 256}}
  render_controls: {}
  prompts: {params: {count: 48}}
  generate_views: {}
  delight: {}
  backproject: {}
  build_patches: {params: {patch_size: 32, patches_per_view: 64}}
  full_250: {stage: train, params: &full {steps: 250, lr: 0.0003, eval_every: 250}}
  full_1000: {stage: train, params: {<<: *full, steps: 750}, inputs: {base: full_250.model}}
  full_3000: {stage: train, params: {<<: *full, steps: 2000}, inputs: {base: full_1000.model}}
  full_6000: {stage: train, params: {<<: *full, steps: 3000}, inputs: {base: full_3000.model}}
  no_geometry_250: {stage: train, params: &nogeo {<<: *full, geometry: false}}
  no_geometry_1000:
    {stage: train, params: {<<: *nogeo, steps: 750}, inputs: {base: no_geometry_250.model}}
  no_geometry_3000:
    {stage: train, params: {<<: *nogeo, steps: 2000}, inputs: {base: no_geometry_1000.model}}
  no_geometry_6000:
    {stage: train, params: {<<: *nogeo, steps: 3000}, inputs: {base: no_geometry_3000.model}}
  per_patch_250: {stage: train, params: &patch {<<: *full, attention: per_patch}}
  per_patch_1000:
    {stage: train, params: {<<: *patch, steps: 750}, inputs: {base: per_patch_250.model}}
  per_patch_3000:
    {stage: train, params: {<<: *patch, steps: 2000}, inputs: {base: per_patch_1000.model}}
  per_patch_6000:
    {stage: train, params: {<<: *patch, steps: 3000}, inputs: {base: per_patch_3000.model}}
  complete_full_250: {stage: complete, inputs: {model: full_250.model}}
  evaluate_full_250:
    {stage: evaluate, inputs: {completion: complete_full_250.texture}, params: {baselines: []}}
  complete_full_1000: {stage: complete, inputs: {model: full_1000.model}}
  evaluate_full_1000:
    {stage: evaluate, inputs: {completion: complete_full_1000.texture}, params: {baselines: []}}
  complete_full_3000: {stage: complete, inputs: {model: full_3000.model}}
  evaluate_full_3000:
    {stage: evaluate, inputs: {completion: complete_full_3000.texture}}
  complete_full_6000: {stage: complete, inputs: {model: full_6000.model}}
  evaluate_full_6000:
    {stage: evaluate, inputs: {completion: complete_full_6000.texture}, params: {baselines: []}}
  complete_no_geometry_250: {stage: complete, inputs: {model: no_geometry_250.model}}
  evaluate_no_geometry_250:
    {stage: evaluate, inputs: {completion: complete_no_geometry_250.texture}, params: {baselines: []}}
  complete_no_geometry_1000: {stage: complete, inputs: {model: no_geometry_1000.model}}
  evaluate_no_geometry_1000:
    {stage: evaluate, inputs: {completion: complete_no_geometry_1000.texture}, params: {baselines: []}}
  complete_no_geometry_3000: {stage: complete, inputs: {model: no_geometry_3000.model}}
  evaluate_no_geometry_3000:
    {stage: evaluate, inputs: {completion: complete_no_geometry_3000.texture}, params: {baselines: []}}
  complete_no_geometry_6000: {stage: complete, inputs: {model: no_geometry_6000.model}}
  evaluate_no_geometry_6000:
    {stage: evaluate, inputs: {completion: complete_no_geometry_6000.texture}, params: {baselines: []}}
  complete_per_patch_250: {stage: complete, inputs: {model: per_patch_250.model}}
  evaluate_per_patch_250:
    {stage: evaluate, inputs: {completion: complete_per_patch_250.texture}, params: {baselines: []}}
  complete_per_patch_1000: {stage: complete, inputs: {model: per_patch_1000.model}}
  evaluate_per_patch_1000:
    {stage: evaluate, inputs: {completion: complete_per_patch_1000.texture}, params: {baselines: []}}
  complete_per_patch_3000: {stage: complete, inputs: {model: per_patch_3000.model}}
  evaluate_per_patch_3000:
    {stage: evaluate, inputs: {completion: complete_per_patch_3000.texture}, params: {baselines: []}}
  complete_per_patch_6000: {stage: complete, inputs: {model: per_patch_6000.model}}
  evaluate_per_patch_6000:
    {stage: evaluate, inputs: {completion: complete_per_patch_6000.texture}, params: {baselines: []}}
