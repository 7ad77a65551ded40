# A small version of the paper's experiment for CI: train + evaluate in well under a minute.
# python train.py configs/quick.yaml && python evaluate.py configs/quick.yaml
system:
  name: quadrotor_1d                       # plant registry key
  true_params: {tau: 0.2, thrust: 10.0, drag: 0.3}     # simulated plant (as quadrotor_1d.yaml)
  nominal_params: {tau: 0.15, thrust: 7.0, drag: 0.0}  # prior model
sensor: {kind: flat_state, indices: [0, 1, 2], noise_std: [0.005, 0.01, 0.05]}  # position, velocity, acceleration
training:
  reference: {kind: t_sin, amplitude: 1.0, omega: 1.0}  # y_ref = A t sin(w t), w [rad/s]
  duration: 5.0                            # [s]
  control_dt: 0.01                         # control and sensor period [s]
  sim_dt: 0.002                            # RK4 step of the plant [s]
  num_points: 80                           # GP training points
  targets: [ekf, exact]                    # posteriors: EKF estimates (main), simulator truth
gp: {optimizer: adam, iterations: 60, lr: 0.3, restarts: 2}   # a short fit (L-BFGS also fits these 80 points)
controllers:
  - {name: nominal_lqr}
  - {name: closed_form}
  - {name: robust_lqr}                     # [5]: inverse GP and ratio-of-Gaussians bound
  - {name: socp, params: {beta_half: 2.0, rho: 625.0, method: exact}}   # filter (17)
  - {name: socp, label: socp_clarabel, params: {beta_half: 2.0, rho: 625.0, method: clarabel}, seeds: [0]}  # timing only
evaluation:
  scenarios:
    - {kind: t_sin, amplitude: 0.2, omegas: [0.3, 0.9]}  # two of the paper's frequencies [rad/s]
  input_bounds: [null, [-0.2617993877991494, 0.2617993877991494]]   # pitch [rad]: none, +-15 deg
  duration: 3.0                            # [s]
  control_dt: 0.01                         # [s]
  sim_dt: 0.002                            # [s]
  seeds: [0]                               # one sensor-noise seed
  state_feedback: [ekf, "true"]            # EKF in the loop, and the true flat state
