# Ablation: uniform world-model replay instead of prioritized replay (SPEC 5).
#   simulus fit --config configs/atari.yaml --config configs/ablations/no_prioritized.yaml --data.env.id Breakout
model:
  variant: "Simulus (no prioritized replay)"
data:
  priority:
    enabled: false
