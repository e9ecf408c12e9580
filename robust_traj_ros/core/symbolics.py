"""One lock for CasADi's symbolic work that runs in threads of its own.

CasADi's numeric evaluation of a function is safe in several threads at once; its
symbolic operations are not guaranteed to be, even in wheels built with thread-safe
symbolics: two NLP builds in their own threads, both in ``Function.factory`` (the
Jacobian and Hessian of IPOPT), ended a test process with a segmentation fault. So the
automatic differentiation of a whole NLP and the creation of its IPOPT instances take
:data:`LOCK`: in the build thread of
:class:`~robust_traj_ros.core.ocp.robust_ocp.RobustOCP` (IPOPT's derivative functions and
the cold instance) and for :class:`~robust_traj_ros.core.ocp.cache.SharedSolver`'s warm
instance and row function. These run one at a time; the graph of the next NLP is still
built, and IPOPT still solves, beside them. Holding it for whole builds or for the small
functions derived from a model was measured: the case-0 start of a robust case then waits
for the robust build, and the flown case 3 from nothing took 5.3-6.4 s instead of 4.9 s.

The lock is re-entrant.
"""

from __future__ import annotations

import threading

__all__ = ["LOCK"]

#: held during the symbolic jobs listed in the module docstring
LOCK = threading.RLock()
