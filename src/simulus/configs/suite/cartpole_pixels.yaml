# Learning suite: CartPole-v1 from 64x64 RGB renders: the image path end to end
# (VQ-VAE training, cached image tokens, the world model on image tokens, the
# controller on codebook latents). Goal: final 100-episode mean >= 200 within 50K
# env steps; not met on this 2-core machine (best final 167.3 over twelve configurations,
# docs/learning_suite.md). Needs pygame and opencv: pip install 'simulus[pixels]'.
#   simulus fit --config configs/suite/cartpole_pixels.yaml
_base_: base.yaml
trainer:
  # 125 epochs collect (50K env steps), 25 more train on the frozen replay: the paper's image
  # benchmark does the same (configs/atari.yaml: 600 epochs, 500 collecting). Finals at epoch 125
  # -> 150: 136.8 -> 167.3, 51.4 -> 75.6, 118.9 -> 84.2 (patch-local base; frame-wide runs resumed
  # this way: 42.8 -> 66.0, 24.4 -> 68.3): within how far a policy swings from epoch to epoch here
  # (docs/learning_suite.md, "Training on after collection")
  max_epochs: 150
  callbacks:
    - class_path: simulus.evaluation.callback.EvaluationCallback
      init_args: {every_n_epochs: 10, episodes: 8, final_episodes: 100, num_envs: 10, temperature: 0.5}
data:
  env:
    id: CartPole-v1
    pixels: {size: 64}
model:
  schedule:
    collection_epochs: 125   # 125 x 400 = 50K env steps
    world_model:
      batch_size: 16         # as dmc_cartpole_balance.yaml: 120 updates of 16 segments, 0.3 updates an env
      steps: 120             # step (the base: 0.1). Resuming finished 0.1 runs for 25 epochs at 120 updates on
                             # their replay (batch 32), no new env steps, raised the final 42.8 -> 66.0 and
                             # 24.4 -> 68.3 (docs/learning_suite.md, CartPole from pixels)
