# Single-link flexible-joint arm (Spong 1987), flat in the link angle (n = 4); normalised
# parameters (I = J = 1, k = 10, M g L = 4.9), see flatgp_torch/systems/flexible_joint.py.
# Train:    python train.py configs/flexible_joint.yaml
# Evaluate: python evaluate.py configs/flexible_joint.yaml
# Measured results and alternatives: docs/experiments.md.
system:
  name: flexible_joint                     # plant registry key (system defaults)
sensor: {kind: flat_state, indices: [0, 1, 2, 3], noise_std: [0.002, 0.005, 0.02, 0.1]}  # link angle and 3 derivatives
ekf:
  process_noise: 3000.0                    # intensity of the white noise driving v' in the EKF
lqr:
  Q: [656.1, 291.6, 48.6, 3.6]             # R [p^8, 4 p^6, 6 p^4, 4 p^2]: closed-loop poles at -p = -3 rad/s
  R: 0.1                                   # LQR input weight
training:
  reference: {kind: t_sin, amplitude: 0.5, omega: 1.0}  # y_ref = A t sin(w t) [rad], w [rad/s]
  duration: 5.0                            # [s]: 4 s of training data + 1 s held out
  num_points: 250                          # GP training points
evaluation:
  scenarios:
    - {kind: t_sin, amplitude: 0.1, omegas: [0.3, 0.5, 0.7, 0.9]}  # [rad], w [rad/s]
  input_bounds: [null, [-4.0, 4.0]]        # motor torque [N m]: none, +-4
