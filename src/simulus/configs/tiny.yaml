# A tiny agent for smoke tests: every phase runs from epoch 1, a few steps each.
# Override the environment with --data.env.id (any modality combination works).
seed_everything: 0
trainer:
  max_epochs: 2
  accelerator: cpu
  devices: 1
  enable_progress_bar: false
  enable_model_summary: false
  log_every_n_steps: 1
  callbacks:
    - class_path: simulus.evaluation.callback.EvaluationCallback
      init_args: {every_n_epochs: 1, episodes: 2, final_episodes: 3, num_envs: 2, max_episode_steps: 50}
data:
  env:
    id: CartPole-v1
  epsilon: 0.1
model:
  schedule:
    env_steps_per_epoch: 40
    collection_epochs: 2
    tokenizer: {steps: 2, batch_size: 4, start_after: 0}
    world_model: {steps: 2, batch_size: 4, start_after: 0}
    controller: {steps: 2, batch_size: 4, start_after: 0}
  tokenizer:
    image: {base_channels: 8, embed_dim: 16, codebook_size: 32, perceptual_weight: 0.0}
  world_model:
    retnet: {d_model: 16, num_layers: 1, num_heads: 2, dropout: 0.0, decay_blocks: [1.0, 4.0], chunk_blocks: 2}
    ensemble_size: 4
    context: 2
    segment_blocks: 4
  controller: {lstm_dim: 16, fuser: [16], embed_dim: 4, image_channels: [8, 4]}
  imagination: {horizon: 3, burn_in: 2}
