# Sourced by reproduce.sh and test.sh (from the repository root, with CAPE_SCRIPT set to the caller's
# name): finds a Python >= 3.12 and makes .venv a complete venv of one. LeRobot 0.6.1 needs 3.12; under
# 3.10 pip fails with "No matching distribution found for lerobot" and leaves a .venv that a plain
# `[ -x .venv/bin/python ]` check would reuse forever, so a wrong-version or half-made .venv is rebuilt.
#
# CAPE_SETUP_CHECK_ONLY=1 stops after the interpreter and .venv check, before any install (for tests).

CAPE_MIN_PYTHON_MINOR=12

# Prints "MAJOR.MINOR.PATCH" of interpreter $1, or nothing when it does not run (a pyenv shim of a
# version that is not installed exits non-zero).
_cape_python_version() {
    "$1" -c 'import sys; print("%d.%d.%d" % sys.version_info[:3])' 2>/dev/null || true
}

# True when version $1 ("X.Y.Z") is at least 3.12.
_cape_version_ok() {
    local major minor
    IFS=. read -r major minor _ <<<"$1"
    [[ "$major" =~ ^[0-9]+$ && "$minor" =~ ^[0-9]+$ ]] || return 1
    ((major > 3 || (major == 3 && minor >= CAPE_MIN_PYTHON_MINOR)))
}

# Sets CAPE_PYTHON and CAPE_PYTHON_VERSION to the first Python >= 3.12 among $PYTHON (alone, when set)
# or python3.12, python3, python; otherwise exits with one line saying what it found.
cape_find_python() {
    local candidates=() found=() label candidate path version
    if [[ -n "${PYTHON:-}" ]]; then candidates=("$PYTHON"); else candidates=(python3.12 python3 python); fi
    for candidate in "${candidates[@]}"; do
        label=$candidate
        [[ -n "${PYTHON:-}" ]] && label="PYTHON=$PYTHON"
        if ! path=$(command -v "$candidate"); then
            found+=("$label: not found")
            continue
        fi
        version=$(_cape_python_version "$path")
        if [[ -z "$version" ]]; then
            found+=("$label: does not run")
        elif _cape_version_ok "$version"; then
            CAPE_PYTHON=$path
            CAPE_PYTHON_VERSION=$version
            return 0
        else
            found+=("$label: Python $version")
        fi
    done
    local joined
    joined=$(printf '%s; ' "${found[@]}")
    echo "$CAPE_SCRIPT: needs Python >= 3.$CAPE_MIN_PYTHON_MINOR, found ${joined%; }." \
        "Install Python 3.12 and rerun, or point at one: PYTHON=/path/to/python3.12 bash $CAPE_SCRIPT" >&2
    exit 1
}

# Why the existing .venv cannot be used (empty when it can, or when there is none).
_cape_venv_problem() {
    local version
    [[ -e .venv || -L .venv ]] || return 0
    if [[ ! -x .venv/bin/python ]]; then
        echo "has no bin/python (a half-made venv)"
        return 0
    fi
    version=$(_cape_python_version .venv/bin/python)
    if [[ -z "$version" ]]; then
        echo "has a bin/python that does not run (its interpreter was moved or removed)"
    elif ! _cape_version_ok "$version"; then
        echo "is Python $version, needs >= 3.$CAPE_MIN_PYTHON_MINOR"
    elif [[ ! -x .venv/bin/pip ]]; then
        echo "has no bin/pip (a half-made venv: an interrupted 'python -m venv' or a missing ensurepip)"
    fi
}

# Keeps a complete .venv of Python >= 3.12; creates or rebuilds it otherwise, finding the interpreter
# before anything is removed or created.
cape_setup_venv() {
    local problem
    problem=$(_cape_venv_problem)
    if [[ -d .venv && -z "$problem" ]]; then
        echo "$CAPE_SCRIPT: using .venv (Python $(_cape_python_version .venv/bin/python))"
    else
        cape_find_python
        if [[ -n "$problem" ]]; then
            echo "$CAPE_SCRIPT: .venv $problem: rebuilding it with $CAPE_PYTHON (Python $CAPE_PYTHON_VERSION)"
            rm -rf .venv
        else
            echo "$CAPE_SCRIPT: creating .venv with $CAPE_PYTHON (Python $CAPE_PYTHON_VERSION)"
        fi
        if ! "$CAPE_PYTHON" -m venv .venv; then
            rm -rf .venv
            echo "$CAPE_SCRIPT: '$CAPE_PYTHON -m venv .venv' failed (on Debian or Ubuntu: apt install" \
                "python3.12-venv); removed the half-made .venv" >&2
            exit 1
        fi
    fi
    if [[ "${CAPE_SETUP_CHECK_ONLY:-}" == 1 ]]; then
        echo "$CAPE_SCRIPT: CAPE_SETUP_CHECK_ONLY=1, stopping before the install"
        exit 0
    fi
}

# pip-installs $1 (a requirement such as -e ".[test]") into .venv; a first install says what it is doing,
# since pip is quiet for minutes while it downloads PyTorch.
cape_install() {
    if [[ -x .venv/bin/cape-reproduce ]]; then
        .venv/bin/pip install -q -e "$1"
    else
        echo "$CAPE_SCRIPT: first install into .venv: LeRobot 0.6.1 with its PyTorch pin (about 6 GB on" \
            "disk, several minutes; pip lists each package as it goes)"
        .venv/bin/pip install -e "$1"
    fi
}
