# Learning suite: CartPole-v1, vector observation + discrete actions.
# Goal: final 100-episode mean >= 400 within 20K env steps.
#   simulus fit --config configs/suite/cartpole.yaml
_base_: base.yaml
trainer:
  max_epochs: 50
data:
  env:
    id: CartPole-v1
model:
  schedule:
    collection_epochs: 50   # 50 x 400 = 20K env steps
