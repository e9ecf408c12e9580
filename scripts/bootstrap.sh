#!/usr/bin/env bash
# Idempotent set-up of the repo-local virtualenv (.venv).
#
# Usage:  scripts/bootstrap.sh        (or: source scripts/bootstrap.sh)
#
# - creates .venv with `python3 -m venv` if missing (or broken)
# - upgrades pip quietly when the venv is created
# - runs `pip install -e '.[ros,test]'` only when setup.py / setup.cfg /
#   package.xml changed since the last successful install
#   (stamp: .venv/.installed-<sha256>)
# Exports nothing; writes only inside the repo (pip's own cache aside).
# Override the interpreter with PYTHON=/path/to/python3.

_robust_traj_bootstrap() (
    set -euo pipefail
    repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
    cd "$repo_root"
    venv="$repo_root/.venv"
    py="${PYTHON:-python3}"
    export PIP_DISABLE_PIP_VERSION_CHECK=1

    if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import sys' >/dev/null 2>&1; then
        "$py" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)' || {
            echo "bootstrap: $py is older than Python 3.10" >&2; exit 1; }
        echo "bootstrap: creating .venv with $("$py" --version 2>&1)"
        rm -rf "$venv"
        "$py" -m venv "$venv"
        if ! "$venv/bin/python" -m pip install -q --upgrade pip >"$venv/.pip-upgrade.log" 2>&1; then
            tail -n 20 "$venv/.pip-upgrade.log" >&2
            echo "bootstrap: pip upgrade failed" >&2
            exit 1
        fi
    fi

    hash="$(cat setup.py setup.cfg package.xml | sha256sum | cut -c1-16)"
    stamp="$venv/.installed-$hash"
    if [ ! -f "$stamp" ]; then
        echo "bootstrap: installing .[ros,test] into .venv (setup.py/setup.cfg/package.xml changed)"
        log="$venv/.pip-install.log"
        if ! "$venv/bin/python" -m pip install -q -e '.[ros,test]' >"$log" 2>&1; then
            tail -n 40 "$log" >&2
            echo "bootstrap: pip install failed (full log: $log)" >&2
            exit 1
        fi
        # MAVProxy, a MAVLink ground station the tests drive non-interactively; without
        # --no-deps it pulls GUI stacks (opencv, wxPython) that the tests never use
        if ! "$venv/bin/python" -m pip install -q --no-deps 'MAVProxy>=1.8' >>"$log" 2>&1; then
            echo "bootstrap: MAVProxy not installed (its test will skip)" >&2
        fi
        rm -f "$venv"/.installed-*
        touch "$stamp"
        echo "bootstrap: done"
    fi
)

_robust_traj_bootstrap "$@"
_robust_traj_bootstrap_rc=$?
unset -f _robust_traj_bootstrap
if (return 0 2>/dev/null); then
    return "$_robust_traj_bootstrap_rc"
fi
exit "$_robust_traj_bootstrap_rc"
