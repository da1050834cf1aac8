# Ablation: no intrinsic reward (the ensemble's disagreement is not added to the
# controller's reward). Use after a benchmark config:
#   simulus fit --config configs/atari.yaml --config configs/ablations/no_intrinsic.yaml --data.env.id Breakout
model:
  variant: "Simulus (no intrinsic reward)"
  imagination:
    intrinsic: false
