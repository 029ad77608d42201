#!/usr/bin/env bash
# Installs the benchmark peers that sklearn-qbsp never depends on:
#   - Weka (M5P) with a Java runtime and compiler (Debian/Ubuntu: the `weka` package and a
#     JDK; the JDK's javac compiles the small helper in benchmarks/peers.py on first use),
#   - the package's `bench` extra from PyPI: River (HoeffdingTreeRegressor, AMFRegressor) and
#     matplotlib (the suites' plots).
# Idempotent: installed pieces are detected and skipped. Run from anywhere:
#   bash benchmarks/install_peers.sh
set -euo pipefail

PYTHON="${PYTHON:-python}"
cd "$(dirname "$0")/.."

have_deb() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }

apt_install() {
    local sudo=""
    if [ "$(id -u)" -ne 0 ]; then sudo="sudo"; fi
    if pgrep -x apt-get >/dev/null || pgrep -x dpkg >/dev/null; then
        echo "another apt-get/dpkg is running; waiting for it to finish..."
        while pgrep -x apt-get >/dev/null || pgrep -x dpkg >/dev/null; do sleep 5; done
    fi
    $sudo apt-get update -q
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q "$@"
}

if command -v apt-get >/dev/null; then
    missing=()
    have_deb weka || missing+=(weka)
    command -v javac >/dev/null || missing+=(default-jdk-headless)
    if [ "${#missing[@]}" -gt 0 ]; then
        apt_install "${missing[@]}"
    else
        echo "weka and a JDK are already installed"
    fi
else
    if ! command -v java >/dev/null || ! command -v javac >/dev/null; then
        echo "no apt-get: install a JDK (java and javac) yourself" >&2
    fi
    if [ -z "${WEKA_JAR:-}" ]; then
        echo "no apt-get: download Weka 3.6+ (weka.jar) and set WEKA_JAR=/path/to/weka.jar" >&2
    fi
fi

"$PYTHON" -m pip install -e ".[bench]"

"$PYTHON" - <<'PY'
from benchmarks.peers import weka_jar, weka_version
print("weka:", weka_jar(), weka_version())
PY
