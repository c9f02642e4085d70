#!/usr/bin/env bash
# Fuzzes the REST API of a live `r3dcgi serve` with schemathesis (every check), then validates
# its /metrics with promtool. Fails on any finding. Runs by hand as well as from .ci/run:
#
#   bash .ci/schemathesis.sh
#
# Environment (all optional):
#   SCHEMATHESIS_VERSION   the PyPI version to install (default below; works with Python 3.11)
#   SCHEMATHESIS_EXAMPLES  most generated cases per operation and phase (default 100)
#   SCHEMATHESIS_TIMEOUT   seconds the whole fuzzing may take before it counts as failed (280)
#   SCHEMATHESIS_SEED      the generator's seed (default 1, so a finding can be reproduced)
#   R3DCGI_BIN             a built r3dcgi binary (default: cargo build, then target/debug/r3dcgi)
#   KEEP_REPORT=1          keep the report and the daemon's log (their path is printed)
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
root="$(pwd)"

version="${SCHEMATHESIS_VERSION:-4.32.5}"
examples="${SCHEMATHESIS_EXAMPLES:-100}"
budget="${SCHEMATHESIS_TIMEOUT:-280}"
seed="${SCHEMATHESIS_SEED:-1}"
tmp_root="${TMPDIR:-/tmp}"

# A venv of its own, reused between runs as long as it holds the pinned version.
venv="$tmp_root/r3dcgi-schemathesis-venv"
if ! "$venv/bin/schemathesis" --version 2>/dev/null | grep -q "version $version\$"; then
    rm -rf "$venv"
    python3 -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "schemathesis==$version"
fi
"$venv/bin/schemathesis" --version

if [ -z "${R3DCGI_BIN:-}" ]; then
    cargo build --quiet --bin r3dcgi
    R3DCGI_BIN="$root/target/debug/r3dcgi"
fi

work="$(mktemp -d "$tmp_root/r3dcgi-schemathesis.XXXXXX")"
pid=""
mounted=""
cleanup() {
    if [ -n "$pid" ]; then
        kill "$pid" 2>/dev/null || true
        wait "$pid" 2>/dev/null || true
    fi
    if [ -n "$mounted" ]; then
        umount "$mounted" 2>/dev/null || true
    fi
    if [ "${KEEP_REPORT:-0}" = 1 ]; then
        echo "report and daemon log kept in $work"
    else
        rm -rf "$work"
    fi
}
trap cleanup EXIT

# A free loopback port: bind port 0 and read back what the kernel chose.
port="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()')"
base="http://127.0.0.1:$port"
token="$(python3 -c 'import secrets; print(secrets.token_hex(24))')"

# The fuzzer sends the largest runs the document allows (2 M patterns of 2^20 bins is terabytes):
# the daemon's own limits keep what it accepts small, and its data directory is bounded too.
mkdir -p "$work/data"
cat >"$work/r3dcgi.toml" <<EOF
[laser]
max_pulses_per_pattern = 16

[layouts]
max_cells = 1024
EOF
if grep -q '^max_run_bytes' deploy/r3dcgi.toml; then
    cat >>"$work/r3dcgi.toml" <<EOF

[limits]
max_patterns_per_run = 4096
max_bins = 4096
max_run_bytes = 67108864
max_data_dir_bytes = 268435456
EOF
elif [ "$(id -u)" = 0 ] && mount -t tmpfs -o size=256m r3dcgi-fuzz "$work/data" 2>/dev/null; then
    # This build has no [limits]: as root, a small tmpfs bounds the data directory instead.
    mounted="$work/data"
else
    echo "error: this r3dcgi has no [limits] section and the data directory cannot be bounded (not root): the fuzzer's largest runs would fill the disk" >&2
    exit 1
fi

R3DCGI_TOKEN="$token" "$R3DCGI_BIN" serve --config "$work/r3dcgi.toml" --backend sim \
    --sim-timing fast --bind "127.0.0.1:$port" --data-dir "$work/data" >"$work/daemon.log" 2>&1 &
pid=$!

for _ in $(seq 1 100); do
    if curl -fsS "$base/v1/health" >/dev/null 2>&1; then
        break
    fi
    if ! kill -0 "$pid" 2>/dev/null; then
        echo "error: r3dcgi serve exited; its log:" >&2
        cat "$work/daemon.log" >&2
        exit 1
    fi
    sleep 0.2
done
curl -fsS "$base/v1/health" >/dev/null

# Every check and every phase (examples, coverage, fuzzing, stateful), bounded per operation by
# --max-examples and in total by `timeout`.
started=$SECONDS
status=0
# From the work directory, so schemathesis's cache (.schemathesis/) is not left in the checkout.
(cd "$work" && timeout --kill-after=10 "$budget" "$venv/bin/schemathesis" \
    --config-file "$root/.ci/schemathesis.toml" run "$base/v1/openapi.json" \
    --checks all \
    --header "Authorization: Bearer $token" \
    --max-examples "$examples" \
    --seed "$seed" \
    --request-timeout 30 \
    --workers 1 \
    --no-color \
    --report junit --report-dir "$work/report") || status=$?
echo "schemathesis took $((SECONDS - started)) s"
if [ "$status" -eq 124 ] || [ "$status" -eq 137 ]; then
    echo "error: schemathesis did not finish within $budget s" >&2
    exit 1
fi
if [ "$status" -ne 0 ]; then
    echo "error: schemathesis reported findings (exit $status); daemon log in $work/daemon.log" >&2
    KEEP_REPORT=1
    exit "$status"
fi

# /metrics in the Prometheus text format (what promtool reads), after the fuzzing filled it.
if command -v promtool >/dev/null 2>&1; then
    curl -fsS -H "Authorization: Bearer $token" -H 'Accept: text/plain' "$base/metrics" >"$work/metrics.txt"
    promtool check metrics <"$work/metrics.txt"
    echo "promtool check metrics: clean ($(grep -c '^r3dcgi_' "$work/metrics.txt") samples)"
else
    echo "error: promtool is missing (Debian package prometheus)" >&2
    exit 1
fi
