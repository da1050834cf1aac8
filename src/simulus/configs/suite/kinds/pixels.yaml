# What a DMC task from pixels sets beyond configs/suite/base.yaml: continuous actions (51 levels
# a dimension) on 500-step episodes that never terminate, with the DMC settings of
# configs/suite/dmc_cartpole_balance.yaml; the image tokenizer, the world model's size and the
# rest come from the base. A task file names it after the base:
#   _base_: [base.yaml, kinds/pixels.yaml]
trainer:
  callbacks:
    - class_path: simulus.evaluation.callback.EvaluationCallback
      init_args: {every_n_epochs: 10, episodes: 8, final_episodes: 100, num_envs: 10, temperature: 0.5}
data:
  epsilon: 0.0               # as configs/dmc.yaml
model:
  schedule:
    critic_warmup_epochs: 5  # as configs/dmc.yaml
    world_model:
      batch_size: 16         # as configs/dmc.yaml: 16 segments of 20 blocks, the base's tokens per update
      steps: 120             # 0.3 updates an agent step, as dmc_cartpole_balance.yaml (the base: 0.1)
  world_model:
    context: 1               # as configs/dmc.yaml
    segment_blocks: 20       # as configs/dmc.yaml: imagination feeds context + horizon = 21 blocks
  controller:
    shared_backbone: false   # as configs/dmc.yaml
  imagination:
    horizon: 20              # as configs/dmc.yaml
    reward_intrinsic: 10.0   # as configs/dmc.yaml
