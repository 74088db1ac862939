#!/usr/bin/env bash
# Bootstrap the tibin development environment in ./.venv (idempotent).
#
#   bash scripts/bootstrap.sh            # core + dev + robot extras, Mesa/Vulkan for SAPIEN
#   TIBIN_SKIP_ROBOT=1 bash scripts/bootstrap.sh   # core + dev only, no ManiSkill/SAPIEN, no Vulkan
#
# Steps (skipped entirely when the stamp in .venv matches, so a second run is a no-op):
#   1. find a Python >= 3.10 ($PYTHON, else python3, python3.13 ... python3.10)
#   2. create .venv if missing (or broken), upgrade pip quietly
#   3. pip install torch==2.13.0 FIRST (the CPU wheel on this machine's disk; any looser
#      torch requirement on an empty venv would pull a multi-GB CUDA build)
#   4. pip install -e '.[dev,robot]' with a constraints file pinning torch==2.13.0
#   5. (robot only) Mesa >= 24.3 lavapipe Vulkan driver: on Debian bookworm as root, from
#      bookworm-backports, whose source stanza is derived from the machine's own
#      /etc/apt/sources.list.d/debian.sources; elsewhere a one-line notice.
#
# Environment knobs:
#   TIBIN_SKIP_ROBOT=1   skip the robot extra and the Mesa/Vulkan step
#   TIBIN_SKIP_APT=1     skip the system packages (Mesa/Vulkan, Chromium)
#   PYTHON=/path/python  interpreter used to create the venv
#   TIBIN_VENV=path      venv location (default: <repo>/.venv)
#
# Helper (used by tests, changes nothing):
#   bash scripts/bootstrap.sh --backports-stanza [SOURCES_FILE] [SUITE]
set -Eeuo pipefail

trap 'rc=$?; echo "bootstrap: FAILED (exit ${rc}) at line ${LINENO}: ${BASH_COMMAND}" >&2; exit "${rc}"' ERR

TORCH_PIN="torch==2.13.0"
MESA_MIN="24.3~"
DEBIAN_SOURCES="/etc/apt/sources.list.d/debian.sources"
BACKPORTS_SOURCES="/etc/apt/sources.list.d/tibin-backports.sources"

log() { echo "bootstrap: $*"; }
die() {
    trap - ERR
    echo "bootstrap: ERROR: $*" >&2
    exit 1
}

# Print a deb822 stanza for SUITE, copied from the first stanza of SOURCES_FILE that lists the
# plain release suite (falls back to the very first stanza), with only `Suites:` replaced.
backports_stanza() {
    local src="${1:-$DEBIAN_SOURCES}" suite="${2:-bookworm-backports}"
    local base="${suite%-backports}"
    [[ -r "$src" ]] || die "cannot read $src"
    awk -v suite="$suite" -v base="$base" '
        BEGIN { RS = ""; FS = "\n" }
        {
            n++; text[n] = $0
            for (i = 1; i <= NF; i++) {
                if ($i ~ /^Suites:/) {
                    split(substr($i, 8), s, /[ \t]+/)
                    for (j in s) if (s[j] == base && !pick) pick = n
                }
            }
        }
        END {
            if (!pick) pick = 1
            if (n == 0) exit 1
            m = split(text[pick], lines, "\n")
            for (i = 1; i <= m; i++) {
                if (lines[i] ~ /^#/) continue
                if (lines[i] ~ /^Suites:/) print "Suites: " suite
                else print lines[i]
            }
        }' "$src"
}

if [[ "${1:-}" == "--backports-stanza" ]]; then
    backports_stanza "${2:-}" "${3:-}"
    exit 0
fi

SELF="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/$(basename "${BASH_SOURCE[0]}")"
ROOT="$(dirname "$(dirname "$SELF")")"
cd "$ROOT"
VENV="${TIBIN_VENV:-$ROOT/.venv}"
STAMP="$VENV/.tibin-bootstrap-stamp"
SKIP_ROBOT="${TIBIN_SKIP_ROBOT:-0}"
SKIP_APT="${TIBIN_SKIP_APT:-0}"
export TI_SKIP_VERSION_CHECK=ON
export PIP_DISABLE_PIP_VERSION_CHECK=1
export PIP_NO_INPUT=1
export DEBIAN_FRONTEND=noninteractive

[[ -f pyproject.toml ]] || die "pyproject.toml not found in $ROOT"

# --- Mesa / Vulkan helpers -------------------------------------------------------------------
pkg_version() { # installed version of a Debian package, or empty
    command -v dpkg-query >/dev/null 2>&1 || return 0
    local st
    st="$(dpkg-query -W -f='${db:Status-Status} ${Version}' "$1" 2>/dev/null || true)"
    [[ "$st" == installed\ * ]] && echo "${st#installed }"
    return 0
}

mesa_ok() {
    local v
    v="$(pkg_version mesa-vulkan-drivers)"
    [[ -n "$v" && -n "$(pkg_version libvulkan1)" ]] || return 1
    dpkg --compare-versions "$v" ge "$MESA_MIN"
}

quietly() { # run "$@" with output to a log; on failure show its tail and stop
    local logf rc=0
    logf="$(mktemp "${TMPDIR:-/tmp}/tibin-bootstrap.XXXXXX")"
    "$@" >"$logf" 2>&1 || rc=$?
    if [[ "$rc" != 0 ]]; then
        tail -n 25 "$logf" >&2
        rm -f "$logf"
        die "'$*' failed with exit $rc"
    fi
    rm -f "$logf"
}

robot_wanted() { [[ "$SKIP_ROBOT" != "1" ]]; }
apt_wanted() { robot_wanted && [[ "$SKIP_APT" != "1" ]]; }

ensure_vulkan() {
    if mesa_ok; then
        log "Mesa Vulkan $(pkg_version mesa-vulkan-drivers) already installed"
        return 0
    fi
    local id="" codename=""
    if [[ -r /etc/os-release ]]; then
        # shellcheck disable=SC1091
        id="$(. /etc/os-release && echo "${ID:-}")"
        codename="$(. /etc/os-release && echo "${VERSION_CODENAME:-}")"
    fi
    if [[ "$(id -u)" != "0" || "$id" != "debian" ]] || ! command -v apt-get >/dev/null 2>&1; then
        log "notice: skipping Mesa/Vulkan (needs root on Debian with apt); install Mesa >= 24.3" \
            "lavapipe (mesa-vulkan-drivers, libvulkan1) yourself for SAPIEN rendering"
        return 0
    fi
    local apt_opts=(-y -q -o DPkg::Lock::Timeout=300 --no-install-recommends)
    if [[ "$codename" == "bookworm" ]]; then
        if [[ -r "$DEBIAN_SOURCES" ]]; then
            log "adding bookworm-backports -> $BACKPORTS_SOURCES"
            backports_stanza "$DEBIAN_SOURCES" bookworm-backports >"$BACKPORTS_SOURCES.tmp"
            mv "$BACKPORTS_SOURCES.tmp" "$BACKPORTS_SOURCES"
        elif ! grep -rqs 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
            die "no $DEBIAN_SOURCES to derive a bookworm-backports source from; add bookworm-backports by hand"
        fi
        log "apt-get update"
        quietly apt-get -q -o DPkg::Lock::Timeout=300 update
        log "apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1"
        quietly apt-get install "${apt_opts[@]}" -t bookworm-backports mesa-vulkan-drivers libvulkan1
    else
        log "apt-get install mesa-vulkan-drivers libvulkan1 ($id ${codename:-unknown})"
        quietly apt-get -q -o DPkg::Lock::Timeout=300 update
        quietly apt-get install "${apt_opts[@]}" mesa-vulkan-drivers libvulkan1
    fi
    mesa_ok || die "Mesa Vulkan is '$(pkg_version mesa-vulkan-drivers)' after install; need >= 24.3"
    log "Mesa Vulkan $(pkg_version mesa-vulkan-drivers) installed"
}

chromium_ok() { command -v chromium >/dev/null 2>&1; }

ensure_chromium() { # headless Chromium renders `tibin view` pages in the tests
    if chromium_ok; then
        return 0
    fi
    local id
    id="$(. /etc/os-release 2>/dev/null && echo "${ID:-}")"
    if [[ "$(id -u)" != "0" || "$id" != "debian" ]] || ! command -v apt-get >/dev/null 2>&1; then
        log "notice: not root on Debian; install Chromium yourself for the viewer's browser test"
        return 0
    fi
    log "apt-get install chromium (headless browser for the viewer test)"
    quietly apt-get -q -o DPkg::Lock::Timeout=300 update
    quietly apt-get install -y -q -o DPkg::Lock::Timeout=300 --no-install-recommends chromium
}

# --- stamp: fast path ----------------------------------------------------------------------
stamp_key() { # $1 = core|full
    { cat pyproject.toml "$SELF"; echo "$1"; } | sha256sum | cut -d' ' -f1
}
KEY_CORE="$(stamp_key core)"
KEY_FULL="$(stamp_key full)"
if robot_wanted; then WANT_KEY="$KEY_FULL"; else WANT_KEY="$KEY_CORE"; fi

if [[ -f "$STAMP" && -x "$VENV/bin/python" ]] && "$VENV/bin/python" -c '' 2>/dev/null; then
    have="$(cat "$STAMP")"
    if [[ "$have" == "$WANT_KEY" || "$have" == "$KEY_FULL" ]]; then
        if [[ "$SKIP_APT" != "1" ]]; then ensure_chromium; fi
        if ! apt_wanted || mesa_ok; then
            exit 0 # up to date
        fi
        ensure_vulkan
        exit 0
    fi
fi

# --- 1. Python -----------------------------------------------------------------------------
find_python() {
    local c
    for c in ${PYTHON:-} python3 python3.13 python3.12 python3.11 python3.10; do
        if command -v "$c" >/dev/null 2>&1 &&
            "$c" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)' 2>/dev/null; then
            command -v "$c"
            return 0
        fi
    done
    return 1
}
PY="$(find_python)" || die "no Python >= 3.10 found (tried \$PYTHON, python3, python3.1x)"
log "using $("$PY" --version 2>&1) at $PY"

# --- 2. venv -------------------------------------------------------------------------------
if [[ -x "$VENV/bin/python" ]] && ! "$VENV/bin/python" -c '' 2>/dev/null; then
    log "$VENV is broken, recreating"
    rm -rf "$VENV"
fi
if [[ ! -x "$VENV/bin/python" ]]; then
    log "creating $VENV"
    "$PY" -m venv "$VENV" || die "python -m venv failed (on Debian: apt-get install python3-venv)"
fi
VPY="$VENV/bin/python"
rm -f "$STAMP"
log "upgrading pip"
"$VPY" -m pip install -qq --upgrade pip

# --- 3. torch first ------------------------------------------------------------------------
log "pip install $TORCH_PIN"
"$VPY" -m pip install -qq "$TORCH_PIN"

# --- 4. the package, editable, torch pinned -----------------------------------------------
CONSTRAINTS="$(mktemp "${TMPDIR:-/tmp}/tibin-constraints.XXXXXX")"
trap 'rm -f "$CONSTRAINTS"' EXIT
echo "$TORCH_PIN" >"$CONSTRAINTS"
if robot_wanted; then EXTRAS="dev,robot"; else EXTRAS="dev"; fi
log "pip install -e '.[$EXTRAS]' (constraint $TORCH_PIN)"
"$VPY" -m pip install -qq -c "$CONSTRAINTS" -e ".[$EXTRAS]"
"$VPY" -c "import importlib.metadata as m, sys; v = m.version('torch'); \
sys.exit(0 if v.split('+')[0] == '${TORCH_PIN#torch==}' else 'torch is ' + v)"

# --- 5. Mesa / Vulkan for SAPIEN -----------------------------------------------------------
if apt_wanted; then
    ensure_vulkan
elif robot_wanted; then
    log "TIBIN_SKIP_APT=1: skipping Mesa/Vulkan"
else
    log "TIBIN_SKIP_ROBOT=1: skipping robot extra and Mesa/Vulkan"
fi

if [[ "$SKIP_APT" != "1" ]]; then ensure_chromium; fi

echo "$WANT_KEY" >"$STAMP"
log "done ($VENV)"
