# @package scenario.noise
# Measurement noise on every state component.
noise_std: [0.01, 0.005, 0.02, 0.02]
seed: 205
