# The paper's experiment (Greeff, Hall & Schoellig, CDC 2021, section V): the 1-D quadrotor
#   x'' = T sin(theta) - gamma x',  theta' = (u - theta) / tau,  y = x  (flat order n = 3).
# Train:    python train.py configs/quadrotor_1d.yaml
# Evaluate: python evaluate.py configs/quadrotor_1d.yaml
# Measured alternatives to these settings, with the commands that reproduce them:
# docs/experiments.md.
system:
  name: quadrotor_1d                       # plant registry key (section V)
  true_params: {tau: 0.2, thrust: 10.0, drag: 0.3}     # simulated plant: tau [s], T [m/s^2], gamma [1/s]
  nominal_params: {tau: 0.15, thrust: 7.0, drag: 0.0}  # prior model of the nominal LQR and GP mean
sensor:
  kind: flat_state                         # noisy entries of the flat state s = [z, v]
  indices: [0, 1, 2]                       # position, velocity, acceleration
  noise_std: [0.005, 0.01, 0.05]           # std per channel [m, m/s, m/s^2] (section V)
  dropout: 0.0                             # probability that a sample is lost
ekf:
  process_noise: 100.0                     # intensity of the white noise driving v' in the EKF
  smooth: true                             # RTS-smooth the training targets offline
  nominal_input: false                     # feed the nominal flat input to the EKF prediction
lqr:
  Q: [20.0, 15.0, 5.0]                     # LQR state weight (diagonal, length n); also the CLF (12)
  R: 0.1                                   # LQR input weight
training:
  reference: {kind: t_sin, amplitude: 1.0, omega: 1.0}   # y_ref = A t sin(w t), w [rad/s]
  duration: 6.25                           # [s]: 5 s of training data (paper) + 1.25 s held out
  control_dt: 0.01                         # control and sensor period [s]
  sim_dt: 0.001                            # RK4 step of the plant [s]
  num_points: 250                          # GP training points, evenly spaced before the held-out block
  held_out_fraction: 0.2                   # last share of the run held out to measure the GP
  seeds: [0, 1, 2, 3, 4]                   # one posterior per seed (sensor noise, GP initialisation)
  targets: [ekf, exact]                    # posteriors: EKF estimates (main), simulator truth (paper)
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
controllers:                               # the paper's comparison (Figure 2), in report order
  # max_training_seeds: K runs an entry on the first K training seeds only (seeds: [...] restricts
  # the noise seeds): the *_clarabel entries decide as their exact twins (agreement 1e-4,
  # tests/control) and are here for the paper's timing, so they run on one training seed and one
  # noise seed: 16 rollouts, 16,000 timed decisions each (every seed: +120 s CPU, experiments.md).
  - {name: nominal_lqr}
  - {name: closed_form}
  - {name: constrained_qp, params: {method: exact}}                        # fast path
  - {name: constrained_qp, label: constrained_qp_clarabel, params: {method: clarabel}, max_training_seeds: 1, seeds: [0]}  # as timed in the paper
  - {name: robust_lqr}                     # [5]: inverse GP, ratio bound (delta 0.05, c0 100)
  - {name: robust_lqr_exact}                                               # our exact-bound variant of [5]
  - {name: socp, params: {beta_half: 2.0, rho: 625.0, method: exact}}      # filter (17), fast path
  - {name: socp, label: socp_clarabel, params: {beta_half: 2.0, rho: 625.0, method: clarabel}, max_training_seeds: 1, seeds: [0]}  # as timed in the paper
evaluation:
  scenarios:
    - {kind: t_sin, amplitude: 0.2, omegas: [0.3, 0.5, 0.7, 0.9]}  # y_ref = A t sin(w t) (Figure 2)
  input_bounds: [null, [-0.2617993877991494, 0.2617993877991494]]  # pitch command [rad]: none, +-15 deg
  duration: 10.0                           # length of each closed-loop run [s]
  control_dt: 0.01                         # control and sensor period [s]
  sim_dt: 0.001                            # RK4 step of the plant [s]
  seeds: [0, 1, 2]                         # sensor-noise seeds of the EKF runs
  state_feedback: [ekf, "true"]            # EKF in the loop, and the true flat state (paper)
  timed_rollouts: first_seeds              # time decisions on training seed 0, noise seed 0 (as the *_clarabel
                                           # entries); the other rollouts share one batched GP query per step
execution:
  workers: auto                            # worker processes: auto = the usable cores
  backend: local                           # local processes, or ray (execution.ray_address)
output:
  runs_root: runs                          # directory of the run directories
