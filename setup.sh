#!/usr/bin/env bash
# Set twin up in .venv beside this script: the system packages the ip controller builds against
# (IPOPT), torch's CPU build, then twin itself (editable) with its extras.
#
#   ./setup.sh                     twin with the extras ip, learn, fmu
#   ./setup.sh --test              the same and the test extra (pytest, ruff, mypy, ...)
#   ./setup.sh --extras learn      these extras in place of the three ('' for none; what an
#                                  earlier run installed stays)
#   ./setup.sh --system-only       only the system packages the extras need, then stop
#
# System packages go in with apt-get: directly as root (a container), through sudo otherwise;
# with neither, the script names what to install and stops. It runs again in seconds: what is
# already there stays. Environment: PYTHON (the interpreter, default python3, >= 3.11);
# TWIN_TORCH_INDEX (an index to take torch from, e.g. https://download.pytorch.org/whl/cpu
# where pip would otherwise pick torch's CUDA build).
set -euo pipefail
cd "$(dirname "$0")"

PYTHON=${PYTHON:-python3}
EXTRAS="ip,learn,fmu"
TEST=0
SYSTEM_ONLY=0
TORCH="torch==2.13.0"
IPOPT_PACKAGES="coinor-libipopt-dev liblapack-dev libblas-dev libmumps-seq-dev pkg-config"

say() { echo "setup: $*"; }
die() { echo "setup: error: $*" >&2; exit 1; }

while [ $# -gt 0 ]; do
    case "$1" in
        --test) TEST=1 ;;
        --extras) [ $# -ge 2 ] || die "--extras needs a value (e.g. --extras learn,fmu)"
                  EXTRAS="$2"; shift ;;
        --extras=*) EXTRAS="${1#--extras=}" ;;
        --system-only) SYSTEM_ONLY=1 ;;
        -h|--help) sed -n '2,/^[^#]/s/^# \{0,1\}//p' "$0"; exit 0 ;;
        *) die "unknown option '$1' (known: --test, --extras LIST, --system-only, --help)" ;;
    esac
    shift
done
[ "$TEST" = 1 ] && EXTRAS="${EXTRAS:+$EXTRAS,}test"
has_extra() { case ",$EXTRAS," in *",$1,"*) return 0 ;; *) return 1 ;; esac; }

command -v "$PYTHON" >/dev/null || die "no '$PYTHON' on PATH: install Python >= 3.11 (Debian: apt-get install python3 python3-venv)"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' ||
    die "twin needs Python >= 3.11; $PYTHON is $("$PYTHON" -c 'import platform; print(platform.python_version())'); set PYTHON to a newer one"

# -- system packages -------------------------------------------------------------------------
in_venv() { [ -x .venv/bin/python ] && .venv/bin/python -c "$1" >/dev/null 2>&1; }

needed=""
if ! in_venv 'import pip' && ! "$PYTHON" -c 'import ensurepip' >/dev/null 2>&1; then
    needed="$needed python3-venv"                      # Debian ships venv's pip apart
fi
if has_extra ip && ! in_venv 'import cyipopt'; then
    pkg-config --exists ipopt 2>/dev/null || needed="$needed $IPOPT_PACKAGES"
    # cyipopt is built from source against that IPOPT: a C compiler and Python's headers
    command -v cc >/dev/null || command -v gcc >/dev/null || needed="$needed gcc"
    "$PYTHON" -c 'import os, sys, sysconfig
sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' ||
        needed="$needed python3-dev"
fi
needed="${needed# }"

if [ -n "$needed" ]; then
    without_ip=""
    has_extra ip && without_ip="; or set up without the ip controller: $0 --extras '$(echo ",$EXTRAS," | sed 's/,ip,/,/; s/^,//; s/,$//')'"
    command -v apt-get >/dev/null ||
        die "no apt-get here: install these packages (their Debian names) with the system's package manager, then run $0 again: $needed$without_ip"
    if [ "$(id -u)" = 0 ]; then
        sudo=""
    elif command -v sudo >/dev/null; then
        sudo="sudo"
    else
        die "these system packages are missing and this user cannot install them (not root, no sudo): $needed. As root: apt-get update && apt-get install -y $needed; then run $0 again$without_ip"
    fi
    say "installing system packages: $needed"
    $sudo env DEBIAN_FRONTEND=noninteractive apt-get update -qq
    # shellcheck disable=SC2086  # one word per package
    $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $needed
fi
[ "$SYSTEM_ONLY" = 1 ] && { say "system packages in place"; exit 0; }

# -- the virtual environment -----------------------------------------------------------------
if ! in_venv 'import pip'; then          # none yet, or one a failed start left without pip
    say "creating .venv with $PYTHON"
    "$PYTHON" -m venv .venv
fi
pip=(.venv/bin/python -m pip --quiet --disable-pip-version-check)

if has_extra learn && ! in_venv "import importlib.metadata as m, sys
sys.exit(m.version('torch').split('+')[0] != '${TORCH#torch==}')"; then
    # torch first, on its own: resolved as a dependency of the learn extra, a bare torch
    # requirement pulls a CUDA build of several GB
    say "installing $TORCH (CPU build)"
    "${pip[@]}" install "$TORCH" ${TWIN_TORCH_INDEX:+--index-url "$TWIN_TORCH_INDEX"}
fi

# twin itself: again only when pyproject.toml changed or an extra is asked for that is not in
# yet (the install is editable, so the code is read from this folder)
hash=$("$PYTHON" -c 'import hashlib, sys; print(hashlib.sha256(open(sys.argv[1], "rb").read()).hexdigest())' pyproject.toml)
had_hash="" had_extras=""
[ -f .venv/.twin-setup ] && read -r had_hash had_extras < .venv/.twin-setup
[ "$had_hash" = "$hash" ] || had_extras=""
missing=""
for extra in ${EXTRAS//,/ }; do
    case ",$had_extras," in *",$extra,"*) ;; *) missing="$missing $extra" ;; esac
done
if [ "$had_hash" != "$hash" ] || [ -n "$missing" ] ||
        ! in_venv "import importlib.metadata as m; m.version('twin')"; then
    say "installing twin${EXTRAS:+ with the extras $EXTRAS} into .venv"
    "${pip[@]}" install -e ".${EXTRAS:+[$EXTRAS]}"
    for extra in $missing; do had_extras="${had_extras:+$had_extras,}$extra"; done
    echo "$hash $had_extras" > .venv/.twin-setup
fi
say "twin $(.venv/bin/python -c 'from importlib import metadata; print(metadata.version("twin"))') is set up in .venv${EXTRAS:+ (extras: $EXTRAS)}; run commands as .venv/bin/python -m twin.run year_33, or after . .venv/bin/activate as twin-run year_33"
