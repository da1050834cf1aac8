# Learning suite: MiniGrid-Empty-6x6-v0, a 2D categorical grid (the 7x7 egocentric
# view of object / colour / state ids) + a categorical (direction), discrete actions.
# Goal: final 100-episode mean >= 0.85 (optimum about 0.96) within 20K env steps.
# Needs the minigrid extra: pip install 'simulus[minigrid]'.
#   simulus fit --config configs/suite/minigrid_empty_6x6.yaml
_base_: base.yaml
trainer:
  max_epochs: 50
data:
  env:
    id: MiniGrid-Empty-6x6-v0
    observation:
      image: {modality: grid, vocab: [11, 6, 3]}   # object, colour, state ids per cell
      direction: {modality: categorical}           # Discrete(4)
      mission: drop                                # a constant text
model:
  schedule:
    collection_epochs: 50   # 50 x 400 = 20K env steps
    # Like Craftax (configs/craftax.yaml: controller from epoch 300 of 10000, rewards
    # weighted 100 : 1), a sparse reward that ends the episode: the controller starts
    # after 10 epochs (4K steps) of random play, so that the world model has trained
    # 360 updates on the few successes stored (6-9 by then) before the policy moves
    # away from them; and a success outweighs the ensemble's JSD, which is positive on
    # every step and so pays for not ending an episode (0.014 a step: 4.7 at gamma
    # 0.997 against a success's reward of at most 1).
    controller: {start_after: 10}
  imagination:
    reward_extrinsic: 100.0
