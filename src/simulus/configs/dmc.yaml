# DeepMind Control proprioception 500K with the paper's hyperparameters (SPEC 1, 8).
#   simulus fit --config configs/dmc.yaml --data.env.id walker-run --seed_everything 0
# 1000 epochs x 500 agent steps (action repeat 2: 1M physics steps).
seed_everything: 0
trainer:
  max_epochs: 1000
  accelerator: auto
  devices: 1
  precision: 32-true
  log_every_n_steps: 50
  callbacks:
    - class_path: simulus.evaluation.callback.EvaluationCallback
      init_args: {every_n_epochs: 50, episodes: 8, final_episodes: 100, num_envs: 8, temperature: 0.5}
    - class_path: simulus.evaluation.rliable_callback.RliableCallback
      init_args: {runs_root: runs/dmc, benchmark: dmc, reps: 2000}
data:
  env:
    id: walker-run
  epsilon: 0.0
  temperature: 1.0
  priority: {enabled: true, alpha: 0.3, initial: 10.0}
model:
  schedule:
    env_steps_per_epoch: 500
    collection_epochs: 1000
    tokenizer: {steps: 0, batch_size: 1, start_after: 0}   # nothing to train for vectors
    world_model: {steps: 300, batch_size: 16, start_after: 15}
    controller: {steps: 100, batch_size: 128, start_after: 20}
    critic_warmup_epochs: 5
  tokenizer: {vector_outer: 6.0, vector_points_per_segment: 32}
  world_model:
    retnet:
      d_model: 192
      num_layers: 10
      num_heads: 3
      ffn_mult: 4
      dropout: 0.1
      decay_blocks: [2.0, 2.0]
      chunk_blocks: 1   # exact for any value (tests); 1 block is the fastest on CPU
      activation_checkpointing: false
    ensemble_size: 4
    reward: {num_bins: 128, low: -15.0, high: 15.0, sigma_ratio: 0.75, classification: true}
    context: 1
    segment_blocks: 20
  controller:
    lstm_dim: 384
    fuser: [384]
    shared_backbone: false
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
    reward_extrinsic: 1.0
    reward_intrinsic: 10.0
    intrinsic: true
  optim:
    world_model: {lr: 0.0002, weight_decay: 0.05, betas: [0.9, 0.999], grad_clip: 3.0, decay_matrices_only: true}
    controller: {lr: 0.0002, weight_decay: 0.01, betas: [0.9, 0.999], grad_clip: 3.0, decay_matrices_only: false}
