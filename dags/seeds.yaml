# Seed replicates of the benchmark's ablation comparison on the two meshes it runs on, the urchin
# and the cylinder: gloss and the per-patch-attention ablation fine-tuned and completed with
# seeds 0-3, each pair evaluated at the benchmark's evaluation cameras (evaluate keeps the DAG's
# seed). Seed 0 is the benchmark's own run: over the benchmark's store (bench/seeds.py --store)
# it and everything upstream are restored, and seeds 1-3 take about 32 minutes per mesh here.
name: seeds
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
  train_s0:    # the benchmark's fine-tune (its seed is the DAG's)
    {stage: train, seed: 0, params: &train {steps: 1000, lr: 0.0003, eval_every: 250, checkpoint_every: 250}}
  train_pp_s0: {stage: train, seed: 0, params: {<<: *train, attention: per_patch}}
  complete_s0: {stage: complete, seed: 0, inputs: {model: train_s0.model}}
  complete_pp_s0: {stage: complete, seed: 0, inputs: {model: train_pp_s0.model}}
  evaluate_s0:
    stage: evaluate
    inputs: {completion: complete_s0.texture, per_patch: complete_pp_s0.texture, no_geometry: null}
  train_s1: {stage: train, seed: 1, params: *train}
  train_pp_s1: {stage: train, seed: 1, params: {<<: *train, attention: per_patch}}
  complete_s1: {stage: complete, seed: 1, inputs: {model: train_s1.model}}
  complete_pp_s1: {stage: complete, seed: 1, inputs: {model: train_pp_s1.model}}
  evaluate_s1:
    stage: evaluate
    inputs: {completion: complete_s1.texture, per_patch: complete_pp_s1.texture, no_geometry: null}
  train_s2: {stage: train, seed: 2, params: *train}
  train_pp_s2: {stage: train, seed: 2, params: {<<: *train, attention: per_patch}}
  complete_s2: {stage: complete, seed: 2, inputs: {model: train_s2.model}}
  complete_pp_s2: {stage: complete, seed: 2, inputs: {model: train_pp_s2.model}}
  evaluate_s2:
    stage: evaluate
    inputs: {completion: complete_s2.texture, per_patch: complete_pp_s2.texture, no_geometry: null}
  train_s3: {stage: train, seed: 3, params: *train}
  train_pp_s3: {stage: train, seed: 3, params: {<<: *train, attention: per_patch}}
  complete_s3: {stage: complete, seed: 3, inputs: {model: train_s3.model}}
  complete_pp_s3: {stage: complete, seed: 3, inputs: {model: train_pp_s3.model}}
  evaluate_s3:
    stage: evaluate
    inputs: {completion: complete_s3.texture, per_patch: complete_pp_s3.texture, no_geometry: null}
