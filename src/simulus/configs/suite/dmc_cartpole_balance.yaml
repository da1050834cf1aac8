# Learning suite: DMC cartpole-balance, vector observation + continuous actions
# (51 levels per dimension), the DMC wrapper (action repeat 2).
# Goal: final 100-episode mean >= 700 within 100K env steps (50K agent steps).
#   simulus fit --config configs/suite/dmc_cartpole_balance.yaml
_base_: base.yaml
trainer:
  max_epochs: 125
  callbacks:
    - class_path: simulus.evaluation.callback.EvaluationCallback
      init_args: {every_n_epochs: 10, episodes: 8, final_episodes: 100, num_envs: 10, temperature: 0.5}
data:
  env:
    id: cartpole-balance
  epsilon: 0.0   # as configs/dmc.yaml
model:
  schedule:
    collection_epochs: 125   # 125 x 400 agent steps = 50K agent steps = 100K env steps
    critic_warmup_epochs: 5  # as configs/dmc.yaml
    world_model:
      batch_size: 16         # as configs/dmc.yaml: 16 segments of 20 blocks, the base's tokens per update
      steps: 120             # 0.3 updates an agent step, 3x the base (configs/dmc.yaml: 0.6; configs/atari.yaml:
                             # 1.0): at the base's 0.1 every seed stayed at the random score until the
                             # last 20K env steps (docs/learning_suite.md)
  world_model:
    context: 1               # as configs/dmc.yaml
    segment_blocks: 20       # as configs/dmc.yaml: imagination feeds context + horizon = 21 blocks; on
                             # 10-block segments the world model degrades past block 10 (docs/learning_suite.md)
  controller:
    shared_backbone: false   # as configs/dmc.yaml
  imagination:
    horizon: 20              # as configs/dmc.yaml
    reward_intrinsic: 10.0   # as configs/dmc.yaml
