# Ablation: no regression-as-classification: the world model's reward head and the
# critic regress with MSE in symlog space instead of the HL-Gauss histogram loss.
#   simulus fit --config configs/atari.yaml --config configs/ablations/no_rac.yaml --data.env.id Breakout
model:
  variant: "Simulus (no RaC)"
  world_model:
    reward: {classification: false}
  controller:
    critic: {classification: false}
