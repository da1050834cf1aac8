# Craftax-1M (Craftax-Symbolic-v1) with the paper's hyperparameters (SPEC 1, 8).
# Needs the craftax extra: pip install -c constraints-cpu.txt -e ".[craftax]"
#   simulus fit --config configs/craftax.yaml --seed_everything 0
# 10000 epochs x 100 steps = 1M steps. Observation: 9x11x4 grid + direction + 47 features.
seed_everything: 0
trainer:
  max_epochs: 10000
  accelerator: auto
  devices: 1
  precision: 32-true
  log_every_n_steps: 50
  callbacks:
    - class_path: simulus.evaluation.callback.EvaluationCallback
      init_args: {every_n_epochs: 500, episodes: 8, final_episodes: 100, num_envs: 8, temperature: 0.5}
    - class_path: simulus.evaluation.rliable_callback.RliableCallback
      init_args: {runs_root: runs/craftax, benchmark: craftax, reps: 2000}
data:
  env:
    id: Craftax-Symbolic-v1
  epsilon: 0.01
  temperature: 1.0
  priority: {enabled: true, alpha: 0.3, initial: 10.0}
model:
  schedule:
    env_steps_per_epoch: 100
    collection_epochs: 10000
    tokenizer: {steps: 0, batch_size: 1, start_after: 0}   # nothing to train for symbolic observations
    world_model: {steps: 100, batch_size: 8, start_after: 250}
    controller: {steps: 50, batch_size: 128, start_after: 300}
    critic_warmup_epochs: 0
  tokenizer: {vector_outer: 6.0, vector_points_per_segment: 32}
  world_model:
    retnet:
      d_model: 256
      num_layers: 5
      num_heads: 4
      ffn_mult: 4
      dropout: 0.1
      decay_blocks: [8.0, 40.0]
      chunk_blocks: 1   # exact for any value (tests); 1 block is the fastest on CPU
      activation_checkpointing: false
    ensemble_size: 4
    reward: {num_bins: 128, low: -15.0, high: 15.0, sigma_ratio: 0.75, classification: true}
    context: 2
    segment_blocks: 20
  controller:
    lstm_dim: 512
    fuser: [512, 512]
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
    horizon: 20
    burn_in: 20
    reward_extrinsic: 100.0
    reward_intrinsic: 1.0
    intrinsic: true
  optim:
    world_model: {lr: 0.0002, weight_decay: 0.05, betas: [0.9, 0.999], grad_clip: 3.0, decay_matrices_only: true}
    controller: {lr: 0.0002, weight_decay: 0.01, betas: [0.9, 0.999], grad_clip: 3.0, decay_matrices_only: false}
