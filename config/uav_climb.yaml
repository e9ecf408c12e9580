# Fixed-wing UAV minimum-time climb (spec section 4, Tables 1-3).
# Angles are in degrees here (deg, deg/s) and converted to radians on load.
# Every number of the problem lives in this file; loading validates each field.
format: robust_traj_ros/problem/1
name: uav_climb
model: fixed_wing_point_mass

constants:            # Table 1 (SI units)
  m: 6.0              # kg
  g: 9.81             # m/s^2
  rho: 1.225          # kg/m^3
  Tmax: 70.632        # N
  S: 0.7              # m^2
  CD0: 0.015          # -   (nominal; uncertain below)
  k: 0.02             # -

uncertain:            # p, nominal p0 and interval P (spec section 4: CD0 +-30 %)
  CD0: {nominal: 0.015, lower: 0.0105, upper: 0.0195, unit: "-"}

states:               # Table 2; initial/final: a number or "free"
  x:     {unit: m,   lower: 0,   upper: .inf, initial: 0,  final: free, scale: 100}
  y:     {unit: m,   lower: 0,   upper: .inf, initial: 0,  final: free, scale: 10}
  h:     {unit: m,   lower: 0,   upper: .inf, initial: 30, final: 100,  scale: 100}
  chi:   {unit: deg, lower: -60, upper: 60,   initial: 0,  final: 0,    scale: 30}
  gamma: {unit: deg, lower: -30, upper: 30,   initial: 0,  final: 0,    scale: 30}
  V:     {unit: m/s, lower: 0,   upper: 20,   initial: 17, final: 17,   scale: 20}

controls:             # Table 2; rate limits per second; initial controls are free
  C_L:     {unit: "-", lower: 0,   upper: 1,  rate: [-0.1, 0.1], scale: 1}
  mu:      {unit: deg, lower: -30, upper: 30, rate: [-30, 30],   scale: 30}
  delta_T: {unit: "-", lower: 0,   upper: 1,  rate: [-0.1, 0.1], scale: 1}

final_time: {lower: 1.0, upper: 10.0, guess: 9.0}   # s, tf <= 10 s

ocp:
  nodes: 100                     # N collocation intervals
  method: trapezoidal            # trapezoidal (article) | hermite-simpson
  # w_ij of cost (1): state -> parameter -> weight [1/(unit_x/unit_p)^2/s]
  sensitivity_weights:
    x: {CD0: 2.0e-6}
  gain_bounds: {lower: -0.5, upper: 0.5}   # (30), element-wise on K(t)
  # (14),(15): worst_case bounds (at p_lb, p_ub) | vertices (every corner of P); default:
  # vertices when np > 1 (for np = 1 the same two points)
  starts:                        # case -> initial guesses tried, the lowest cost kept
    1: [guess, slow_climb, continuation]   # case 1 can have a near-nominal local optimum
  gain_hold: 1                   # one gain K per node (M > 1: K held over M intervals)
  gain_regularization: 0.0       # rho int |K|^2 dt > 0: the smallest gains giving the optimal K S

certificate:                     # core/ocp/certificate.py: are the plan's S the flown system's?
  tolerance: 0.05                # max |S_plan - S_true| / max |S_true|, per state
  floor: 1.0e-4                  # under max |S_true|: of the state's scale over P's half width
  substeps: 20                   # RK4 steps per interval
# At N = 100 cases 0, 1 and 3 pass, and so do the flight plans of cases 2 and 3. Case 2 of
# the ocp section (the article's form, what `compare` reproduces) fails: its gains cancel
# S_x at the nodes (below 1e-3 after t = 1 s) while the continuous-time S_x of the same
# gains reaches 0.55 m per unit CD0; trapezoidal's O(h^2) error is as large as what the
# cancellation leaves (docs/method.md 7.12). Hermite-Simpson (`--method hermite-simpson`
# or ocp.method_by_case: {2: hermite-simpson}) passes.

solver:
  max_iter: 3000
  tol: 1.0e-8
  acceptable_tol: 1.0e-6
  print_level: 0
  mu_init: 1.0e-3       # warm starts (cases 1-3 start from case 0) need a small barrier; also robust cold
  # Speed (docs/performance.md "Levers"). Both keep every plan's optimum and the
  # flown plans bit for bit (case 1 is nobody's initial guess):
  mumps_mem_percent: 50 # MUMPS workspace 1.5x its estimate, not 11x: no page faults per factorization
  case1.mu_init: 1.0e-2 # per-case barrier start: case 1 111 -> 51 iterations from case 0's plan
  case0.mu_init: 1.0e-2 # case 0's own plan: 87 -> 35 iterations, the same optimum at N = 100, 200
  # (the article's formulation; the trim-ending flight case 0 at N = 100 finds a faster one)
  start.mu_init: 1.0e-3 # the case-0 solve the robust cases start from keeps 1e-3: on coarse
  # grids 1e-2 reaches another (faster) case-0 optimum, and the robust cases' gains, of
  # which only K S is determined (ocp.gain_regularization), fly worse from it (case 2
  # through the nodes at N = 50: 0.13 -> 0.33 m). The robust plans are the ones before.
  # Not shipped: case2.mumps_pivtol 1e-8 (17 -> 9 ms/it), the same tf and cost, other gains
  # that fly case 2 worse in the same way.

validation:                      # spec section 6
  sim_dt: 0.001                  # s, fixed-step RK4 of the independent simulation
  monte_carlo_samples: 20
  seed: 1
  estimate_error: 0.05           # case 3 fed an estimate off by 5 % of CD0

flight:                          # the flown system (robust-traj stress / fly, the nodes)
  bounded_updates: true          # worst-case update constraints (14),(15) on case 2 too
  gain_rate_limit: 0.5           # |dK/dt| <= 0.5 per second, element-wise
  update_delay: 1.5              # s: gains zero until the CD0 estimate has converged
  rate_hz: 50                    # controller rate, sample and hold
  hold_compensation: true        # reference and update taken at the middle of the hold
  estimate_weighting: none       # none | shrink (confidence-weighted estimate)
  terminal_trim: true            # cases 0, 1, 3 end on a trim (lift = weight, thrust =
                                 #  drag, wings level): a final control the aircraft can
                                 #  hold after tf; costs 1.04 s of climb time, so:
  final_time_upper: 12.0         # s, tf bound of the flown plans (with the article's
                                 #  10 s coarse grids find no trim-ending climb)
  terminal_weights:              # robust end state: wf_ij S_ij(tf)^2 added to the cost
    h: {CD0: 1.0e-6}
    chi: {CD0: 1.0e-3}
    gamma: {CD0: 1.0e-3}
