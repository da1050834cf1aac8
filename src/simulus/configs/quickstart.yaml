# Quickstart: Simulus on gymnasium CartPole-v1 with a small model; trains on a
# CPU in minutes.  simulus fit --config configs/quickstart.yaml
seed_everything: 0
trainer:
  max_epochs: 50
  accelerator: cpu
  devices: 1
  log_every_n_steps: 50
  callbacks:
    - class_path: simulus.evaluation.callback.EvaluationCallback
      init_args: {every_n_epochs: 5, episodes: 8, final_episodes: 100, num_envs: 10, temperature: 0.5}
data:
  env:
    id: CartPole-v1
  epsilon: 0.01
  temperature: 1.0
  priority:
    enabled: true
    alpha: 0.3
    initial: 10.0
model:
  schedule:
    env_steps_per_epoch: 400
    collection_epochs: 50
    tokenizer: {steps: 0, batch_size: 1, start_after: 0}
    world_model: {steps: 40, batch_size: 32, start_after: 1}
    controller: {steps: 40, batch_size: 64, start_after: 2}
  world_model:
    retnet:
      d_model: 64
      num_layers: 2
      num_heads: 2
      dropout: 0.1
      decay_blocks: [4.0, 16.0]
      chunk_blocks: 1   # exact for any value (tests); 1 block is the fastest on CPU
    ensemble_size: 4
    context: 2
    segment_blocks: 10
  controller:
    lstm_dim: 128
    fuser: [128]
    shared_backbone: true
    gamma: 0.99
    lam: 0.95
    entropy_weight: 0.001
  imagination:
    horizon: 15
    burn_in: 5
    reward_extrinsic: 1.0
    reward_intrinsic: 1.0
  optim:
    world_model: {lr: 0.001, weight_decay: 0.05, grad_clip: 3.0, decay_matrices_only: true}
    controller: {lr: 0.001, weight_decay: 0.01, grad_clip: 3.0}
