# Issue 12: the planar quadrotor (flat outputs x and z, orders 3 + 3, inputs thrust rate and
# commanded pitch), one GP per flat output trained as one batch, the multi-input SOCP filter
# with a flat-state chance constraint.
# python train.py configs/planar_quadrotor.yaml && python evaluate.py configs/planar_quadrotor.yaml
system:
  name: planar_quadrotor                   # plant registry key: z = [x, x', x'', z, z', z''], u = (thrust rate, pitch command)
  true_params: {tau: 0.2, thrust_gain: 1.0, drag: 0.3}    # simulated plant: pitch time constant [s], thrust-rate gain, drag [1/s]
  nominal_params: {tau: 0.15, thrust_gain: 0.7, drag: 0.0}  # prior model: pitch loop too fast, thrust gain 30% low, no drag
sensor: {kind: flat_state, indices: [0, 1, 2, 3, 4, 5], noise_std: [0.005, 0.01, 0.05, 0.005, 0.01, 0.05]}  # position, velocity, acceleration of both axes
ekf: {process_noise: 100.0, smooth: true}  # white-noise intensity driving each flat input's derivative; RTS-smoothed training targets
lqr:
  Q: [20.0, 15.0, 5.0, 20.0, 15.0, 5.0]    # diagonal state weight, the 1-D paper's weights on each axis (length n = 6)
  R: 0.1                                   # input weight of each flat input (x''', z''')
training:
  reference: {kind: per_axis_t_sin, amplitudes: [0.6, 0.4], omega: 1.0, omega_ratios: [1.0, 1.3]}  # y_i = A_i t sin(w r_i t): both axes excited at unrelated frequencies, thrust > 0, |pitch| < 28 deg
  duration: 6.25                           # [s]; the last held_out_fraction (1.25 s) is held out
  control_dt: 0.01                         # control and sensor period [s]
  sim_dt: 0.002                            # RK4 step of the plant [s]
  num_points: 250                          # GP training points per flat output
  targets: [ekf, exact]                    # posteriors: EKF/RTS estimates of s = [z, v] (main), simulator truth
gp: {optimizer: adam, iterations: 120, lr: 0.1, restarts: 2}  # per targets entry one batched Adam fit of 2 outputs x 2 restarts
controllers:
  - {name: nominal_lqr}                    # feedback linearisation with the nominal model, LQR outer loop
  - {name: closed_form}                    # GP-mean feedback linearisation (least squares over u)
  - {name: constrained_qp}                 # GP-mean tracking QP under the input bounds
  - {name: socp, params: {beta_half: 2.0, rho: 625.0, method: exact}}   # the multi-input stability filter, fast path
  - {name: socp, label: socp_clarabel, params: {beta_half: 2.0, rho: 625.0, method: clarabel}}  # the same filter by cvxpy + Clarabel (reference path)
state_constraints:
  - {a: [1.0, 0.0, 0.0, 0.0, 0.0, 0.0], b: 0.51, epsilon: 0.05}  # a wall at x = 0.51 m, 1 cm beyond the circle's and the figure eight's x = 0.5 m, held with 95%
evaluation:
  scenarios:
    - {kind: circle, amplitude: 0.5, omegas: [0.5, 1.0]}          # radius 0.5 m at w [rad/s]
    - {kind: figure_eight, amplitude: 0.5, omegas: [0.5]}         # (0.5 sin w t, 0.5 sin 2 w t)
    - {kind: per_axis_t_sin, amplitude: 0.05, amplitudes: [0.05, 0.05], omegas: [0.9]}  # y_i = 0.05 t sin(w t) on both axes
  input_bounds: [null, [null, [-0.05, 0.05]]]  # none; pitch command within +-0.05 rad (2.9 deg, about what the circle at w = 1 needs), thrust rate free
  duration: 8.0                            # [s]
  control_dt: 0.01                         # [s]
  sim_dt: 0.002                            # [s]
  seeds: [0]                               # one sensor-noise seed
  state_feedback: [ekf, "true"]            # sensors and the vector-state EKF in the loop, and the true flat state
execution: {workers: 2}                    # rollout batches on both cores
