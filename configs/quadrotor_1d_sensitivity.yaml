# Sensitivity of the SOCP filter (17) to its slack weight rho and confidence scale beta^(1/2),
# with the paper's training (configs/quadrotor_1d.yaml, 5 training seeds).
# Train:    python train.py configs/quadrotor_1d_sensitivity.yaml
# Evaluate: python evaluate.py configs/quadrotor_1d_sensitivity.yaml
# or reuse a paper training run: evaluate.py configs/quadrotor_1d_sensitivity.yaml \
#     --posterior runs/quadrotor_1d/<run>-train/posterior.safetensors
# The same sweep from the paper config alone, on the command line:
#   python evaluate.py configs/quadrotor_1d.yaml \
#     --set 'evaluation.sweeps={controllers.4.params.rho: [625, 1e4, 1e6]}'
# The report's "Sweeps" section draws tracking error, CLF-condition rate and slack activity
# against each swept value; docs/experiments.md shows the figures.
system:
  name: quadrotor_1d                       # as configs/quadrotor_1d.yaml
  true_params: {tau: 0.2, thrust: 10.0, drag: 0.3}     # simulated plant: tau [s], T [m/s^2], gamma [1/s]
  nominal_params: {tau: 0.15, thrust: 7.0, drag: 0.0}  # prior model of the nominal LQR and GP mean
sensor:
  kind: flat_state                         # noisy entries of the flat state s = [z, v]
  indices: [0, 1, 2]                       # position, velocity, acceleration
  noise_std: [0.005, 0.01, 0.05]           # std per channel [m, m/s, m/s^2] (section V)
ekf:
  process_noise: 100.0                     # intensity of the white noise driving v' in the EKF
lqr:
  Q: [20.0, 15.0, 5.0]                     # LQR state weight (diagonal); also the CLF (12)
  R: 0.1                                   # LQR input weight
training:
  reference: {kind: t_sin, amplitude: 1.0, omega: 1.0}   # y_ref = A t sin(w t), w [rad/s]
  duration: 6.25                           # [s]: 5 s of training data (paper) + 1.25 s held out
  control_dt: 0.01                         # control and sensor period [s]
  sim_dt: 0.001                            # RK4 step of the plant [s]
  num_points: 250                          # GP training points, evenly spaced before the held-out block
  held_out_fraction: 0.2                   # last share of the run held out to measure the GP
  seeds: [0, 1, 2, 3, 4]                   # one posterior per seed (sensor noise, GP initialisation)
gp:
  alpha_kernel: {kind: rbf, ard: true, min_lengthscale: 0.5}  # k_alpha of kernel (10): ScaleKernel(RBF(ARD)); l >= 0.5 (experiments.md)
  beta_kernel: {kind: rbf, ard: true}      # k_beta of kernel (10)
  nominal_mean: true                       # prior mean alpha_hat + beta_hat u: the GP learns the residual
  iterations: 100                          # optimiser steps of the marginal-likelihood fit
  lr: 1.0                                  # L-BFGS step length
  restarts: 4                              # differently initialised fits, best marginal likelihood kept
  optimizer: lbfgs                         # reaches the optimum's long alpha lengthscales (experiments.md)
  dtype: float64                           # training precision
  threads: 1                               # torch/BLAS threads of the fit
controllers:
  - {name: socp, params: {beta_half: 2.0, rho: 625.0, method: exact}}   # filter (17), swept below
evaluation:
  scenarios:
    - {kind: t_sin, amplitude: 0.2, omegas: [0.3, 0.9]}  # slowest and fastest of Figure 2 [rad/s]
  input_bounds: [null, [-0.2617993877991494, 0.2617993877991494]]  # pitch command [rad]: none, +-15 deg
  duration: 10.0                           # [s]
  control_dt: 0.01                         # [s]
  sim_dt: 0.001                            # [s]
  seeds: [0]                               # one sensor-noise seed of the EKF runs
  state_feedback: [ekf, "true"]            # EKF in the loop, and the true flat state (paper)
  sweeps:                                  # cartesian product: 3 x 3 points
    controllers.0.params.rho: [625.0, 10000.0, 1000000.0]   # slack weight (paper: 625)
    controllers.0.params.beta_half: [1.0, 2.0, 3.0]         # confidence scale (paper: 2)
execution:
  workers: auto                            # worker processes: auto = the usable cores
output:
  runs_root: runs                          # directory of the run directories
