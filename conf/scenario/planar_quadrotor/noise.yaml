# @package scenario.noise
# Gaussian sensor noise on every measured state (the whole control law, stabilizer included,
# acts on the measurement): std per [x, y, theta, xdot, ydot, thetadot].
noise_std: [0.02, 0.02, 0.01, 0.05, 0.05, 0.05]
seed: 105
