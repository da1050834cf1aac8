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
