# Torque-driven damped pendulum, flat in the angle (n = 2), measured at its tip.
# Train:    python train.py configs/pendulum.yaml
# Evaluate: python evaluate.py configs/pendulum.yaml
# Measured results and alternatives: docs/experiments.md.
system:
  name: pendulum                           # plant registry key (system defaults)
sensor: {kind: pendulum_tip, noise_std: [0.005, 0.005]}   # tip position (x, y) [m], std per channel
ekf:
  process_noise: 1000.0                    # intensity of the white noise driving v' in the EKF
lqr: {Q: [20.0, 5.0], R: 0.1}              # LQR weights (length n = 2); also the CLF
training:
  reference: {kind: t_sin, amplitude: 0.5, omega: 1.0}  # y_ref = A t sin(w t) [rad], w [rad/s]
  duration: 6.25                           # [s]: 5 s of training data + 1.25 s held out
  num_points: 250                          # GP training points
evaluation:
  scenarios:
    - {kind: t_sin, amplitude: 0.1, omegas: [0.3, 0.5, 0.7, 0.9]}  # [rad], w [rad/s]
  input_bounds: [null, [-4.0, 4.0]]        # torque [N m]: none, +-4 (gravity alone needs 4.9 sin y)
