# The learning suite's shared small base (benchmarks/learning_suite.py): one
# configuration for every task, as the paper uses one per benchmark. A task's file
# (`_base_: base.yaml`) sets only what its environment dictates: the env id and its
# modality mapping, the budget, and what the paper's benchmark configs vary per
# benchmark. Model sizes, schedule ratios, learning rates and horizons live here.
#   simulus fit --config configs/suite/cartpole.yaml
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
  epsilon: 0.01
  temperature: 1.0
  priority: {enabled: true, alpha: 0.3, initial: 10.0}
model:
  schedule:
    env_steps_per_epoch: 400
    collection_epochs: 50
    # image tasks only (nothing to train otherwise). The tokenizer stops after 25 epochs (1,000
    # updates, 10K frames; not in the paper, which trains it to the end): the world model then
    # learns on fixed tokens, and the replay's cached tokens stay valid, so epochs stop
    # re-encoding every sampled frame (docs/learning_suite.md, CartPole from pixels).
    tokenizer: {steps: 40, batch_size: 64, start_after: 0, stop_after: 25}
    world_model: {steps: 40, batch_size: 32, start_after: 1}
    controller: {steps: 40, batch_size: 64, start_after: 2}
  tokenizer:
    # a small VQ-VAE for 64x64 frames: 4 downsamplings -> 4x4 = 16 tokens (the paper's 8x8 =
    # 64 tokens make a CPU world-model step ~3x dearer, and pixel CartPole's seed 0 ended at 10.9
    # with them, below random: docs/learning_suite.md) of 128 codes; embed_dim = the WM
    # d_model (the codebook vectors are the WM image-token embeddings). Entries chosen less
    # than once a batch are restarted (not in the paper): without restarts 15-30 entries stay
    # alive and a CartPole pole tilted 0..16 degrees gets one and the same tokens. 128, not
    # the paper's 512: with restarts 512 live entries split a patch so finely that 28% of
    # tokens change between frames where the patch's pixels do not (128: 10%), which the
    # world model must then predict (benchmarks/vq_pole_study.py; docs/learning_suite.md, CartPole from pixels).
    # patch_local (not in the paper): each token encodes its own 16x16 patch alone, so a token
    # changes only where its pixels do; pixel CartPole finals at epoch 125 136.8, 51.4 and 118.9 with it against
    # 46.4 and 46.2 with the paper's frame-wide encoder (3 and 2 seeds; docs/learning_suite.md).
    image: {base_channels: 16, channel_mult: [1, 2, 4, 4, 4], embed_dim: 64, codebook_size: 128,
            perceptual_weight: 0.0, restart_unused_codes: 1.0, patch_local: true}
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
    image_channels: [32, 16]
    gamma: 0.997   # the paper's 0.99 weighs a failure 300 steps ahead at 5%: suite episodes last up to 500 steps
    lam: 0.95
    entropy_weight: 0.001
  imagination:
    horizon: 15
    burn_in: 5
    reward_extrinsic: 1.0
    reward_intrinsic: 1.0
  optim:
    tokenizer: {lr: 0.0003, weight_decay: 0.01, grad_clip: 10.0}
    world_model: {lr: 0.001, weight_decay: 0.05, grad_clip: 3.0, decay_matrices_only: true}
    controller: {lr: 0.001, weight_decay: 0.01, grad_clip: 3.0}
