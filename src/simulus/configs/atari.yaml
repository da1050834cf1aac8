# Atari 100K with the paper's hyperparameters (SPEC 1, 8; paper appendix tables).
#   simulus fit --config configs/atari.yaml --data.env.id Breakout --seed_everything 0
# 600 epochs x 200 agent steps: 100K steps (400K frames); collection stops after
# epoch 500. The perceptual loss needs the VGG16/LPIPS weights on disk (see
# simulus fetch-weights), or --model.tokenizer.image.perceptual_weight 0.
seed_everything: 0
trainer:
  max_epochs: 600
  accelerator: auto
  devices: 1
  precision: 32-true
  log_every_n_steps: 50
  callbacks:
    - class_path: simulus.evaluation.callback.EvaluationCallback
      init_args: {every_n_epochs: 20, episodes: 8, final_episodes: 100, num_envs: 8, temperature: 0.5}
    - class_path: simulus.evaluation.rliable_callback.RliableCallback
      init_args: {runs_root: runs/atari, benchmark: atari, reps: 2000}
    - class_path: simulus.visualize.ImageLoggingCallback
      init_args: {every_n_epochs: 20, frames: 8, rollouts: 2, rollout_steps: 10}
data:
  env:
    id: Breakout
  epsilon: 0.01
  temperature: 1.0
  temperature_overrides: {Freeway: 0.01}
  priority: {enabled: true, alpha: 0.3, initial: 10.0}
model:
  schedule:
    env_steps_per_epoch: 200
    collection_epochs: 500
    tokenizer: {steps: 200, batch_size: 128, start_after: 5}
    world_model: {steps: 200, batch_size: 32, start_after: 25}
    controller: {steps: 80, batch_size: 128, start_after: 50}
    critic_warmup_epochs: 0
  tokenizer:
    image:
      image_size: 64
      base_channels: 64
      channel_mult: [1, 2, 4, 8]
      embed_dim: 256
      codebook_size: 512
      commitment_weight: 1.0
      perceptual_weight: 1.0
  world_model:
    retnet:
      d_model: 256
      num_layers: 10
      num_heads: 4
      ffn_mult: 4
      dropout: 0.1
      decay_blocks: [4.0, 16.0]
      chunk_blocks: 1   # exact for any value (tests); 1 block is the fastest on CPU
      activation_checkpointing: false
    ensemble_size: 4
    reward: {num_bins: 128, low: -15.0, high: 15.0, sigma_ratio: 0.75, classification: true}
    context: 2
    segment_blocks: 10
  controller:
    lstm_dim: 512
    fuser: [512]
    shared_backbone: true
    embed_dim: 64
    image_channels: [128, 64]
    continuous_levels: 51
    critic: {num_bins: 128, low: -15.0, high: 15.0, sigma_ratio: 0.75, classification: true}
    gamma: 0.99
    lam: 0.95
    entropy_weight: 0.001
    return_scale_window: 500
    return_percentiles: [2.5, 97.5]
  imagination:
    horizon: 10
    burn_in: 20
    reward_extrinsic: 1.0
    reward_intrinsic: 1.0
    intrinsic: true
  optim:
    tokenizer: {lr: 0.0001, weight_decay: 0.01, betas: [0.9, 0.999], grad_clip: 10.0, decay_matrices_only: false}
    world_model: {lr: 0.0002, weight_decay: 0.05, betas: [0.9, 0.999], grad_clip: 3.0, decay_matrices_only: true}
    controller: {lr: 0.0002, weight_decay: 0.01, betas: [0.9, 0.999], grad_clip: 3.0, decay_matrices_only: false}
