"""The method, free of ROS imports (a test walks the imports to check it).

Sub-packages, from the bottom up (each imports only the ones listed before it):

* :mod:`.checks`, :mod:`.jsonio` -- input validation (:class:`~.checks.ConfigError`), JSON output;
  :mod:`.atomic` -- complete-or-absent output files; :mod:`.codegen` -- CasADi functions
  compiled once per machine (the same numbers as CasADi's virtual machine);
* :mod:`.model` -- the symbolic model xdot = f(x, u; p), the UAV point mass, trim;
* :mod:`.ocp` -- the robust OCP (description, transcriptions, solve), the plan, re-plans;
* :mod:`.control` -- the control laws (8) and (13) and the tracking controller;
  :mod:`.estimation` -- the energy-balance drag EKF;
* :mod:`.sim` -- the vehicle (RK4 of the true dynamics) and the independent simulation;
* :mod:`.problem` -- problem files (YAML): model, OCP, validation and flight settings;
* :mod:`.evaluation` -- the flown loop, the validation protocol, metrics, faults.
"""
