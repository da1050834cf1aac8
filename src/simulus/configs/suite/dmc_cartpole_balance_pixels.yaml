# Learning suite: DMC cartpole-balance from 64x64 RGB renders only, DreamerV3's DMC-vision
# protocol (camera 0, 64x64 frames, action repeat 2, no proprioceptive state observed).
# Goal: final 100-episode mean >= 700 within 100K env steps (50K agent steps); DreamerV3's
# 10 seeds average 591 at 50K env steps and 945 at 100K. Renders with MuJoCo's offscreen GL:
#   MUJOCO_GL=egl simulus fit --config configs/suite/dmc_cartpole_balance_pixels.yaml
_base_: [base.yaml, kinds/pixels.yaml]
trainer:
  max_epochs: 125
data:
  env:
    id: cartpole-balance
    kwargs:
      image: true            # 64x64 RGB frames of camera 0 (DreamerV3's camera for cartpole)
      proprio: false         # the proprioceptive state is not observed
      render_height: 64
      render_width: 64
      action_repeat: 2
      # a 1024x1024 shadow map, half the model's 2048: half a frame's cost under software GL, and
      # frames within a few shadow-edge pixels of dm_control's physics.render (0.2-0.3 a frame
      # on average; null renders the model's own, byte for byte; benchmarks/render_fps.py)
      shadow_size: 1024
model:
  schedule:
    collection_epochs: 125   # 125 x 400 agent steps = 50K agent steps = 100K env steps
