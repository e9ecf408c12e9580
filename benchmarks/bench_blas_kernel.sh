#!/usr/bin/env bash
# CasADi's BLAS kernel against scipy's, on one solve (docs/performance.md, "CasADi's BLAS
# kernel"). CasADi's wheel bundles OpenBLAS built for the CORE2 target alone; scipy's wheel
# bundles a DYNAMIC_ARCH OpenBLAS whose symbols carry a scipy_ prefix. This script copies
# the casadi package to a scratch directory and replaces its libcasadi-tp-openblas with a
# shim of jump trampolines (dgemm_ -> scipy_dgemm_, ... for every symbol CasADi's libraries
# take from it), then solves the flown case 3 with each, alternating, and prints the IPOPT
# time, the iterations and a hash of the plan. Nothing in .venv is changed.
#
#   bash benchmarks/bench_blas_kernel.sh [repeats, default 3]
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
repeats="${1:-3}"
py=.venv/bin/python
site=$($py -c 'import casadi, os; print(os.path.dirname(os.path.dirname(casadi.__file__)))')
cas="$site/casadi"
scipy_blas=$(ls "$site"/scipy.libs/libscipy_openblas-*.so | head -1)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cp -r "$cas" "$work/casadi"
need=$(for f in "$cas"/*.so*; do
         if readelf -d "$f" 2>/dev/null | grep -q libcasadi-tp-openblas; then
           nm -D --undefined-only "$f" | awk '{print $2}'
         fi
       done | sort -u)
prov=$(nm -D --defined-only "$cas/libcasadi-tp-openblas.so.0" | awk '{print $3}' | sort -u)
nm -D --defined-only "$scipy_blas" | awk '{print $3}' > "$work/scipy_symbols"
{
  for s in $(comm -12 <(echo "$need") <(echo "$prov")); do
    grep -qx "scipy_$s" "$work/scipy_symbols" || { echo "no scipy_$s in $scipy_blas" >&2; exit 1; }
    printf '.globl %s\n.type %s, @function\n%s:\n    jmp scipy_%s@PLT\n' "$s" "$s" "$s" "$s"
  done
  echo '.section .note.GNU-stack,"",@progbits'
} > "$work/shim.s"
gcc -shared -o "$work/shim.so" -Wl,-soname,libcasadi-tp-openblas.so.0 "$work/shim.s" \
    "$scipy_blas" -Wl,-rpath,"$(dirname "$scipy_blas")"
for f in libcasadi-tp-openblas.so libcasadi-tp-openblas.so.0 libcasadi-tp-openblas.so.0.3; do
  cp "$work/shim.so" "$work/casadi/$f"
done
solve='
import hashlib, numpy as np
from robust_traj_ros.core.problem import load_problem
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP
pb = load_problem()
p = RobustOCP(pb.model, pb.flight_ocp, 3).solve()
h = hashlib.sha256(np.concatenate([p.x.ravel(), p.u.ravel(), p.S.ravel(), p.K.ravel(),
                                   [p.tf]]).tobytes()).hexdigest()[:12]
print(f"{p.stats.iterations} it, IPOPT {p.stats.solve_time_s:.3f} s, tf {p.tf:.9f}, plan {h}")
'
for i in $(seq "$repeats"); do
  echo "casadi's OpenBLAS (CORE2):   $($py -c "$solve")"
  echo "scipy's OpenBLAS ($($py -c "import ctypes; l = ctypes.CDLL('$scipy_blas'); f = l.scipy_openblas_get_corename; f.restype = ctypes.c_char_p; print(f().decode())")): $(PYTHONPATH="$work" $py -c "$solve")"
done
