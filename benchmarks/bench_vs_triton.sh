#!/usr/bin/env bash
# `offboard serve` and Triton side by side, in one run, on the same machine, the same bundle and
# the same client (`offboard bench`, FP16 embeddings, the car's CloudClient): 1 car at 20 Hz,
# 16 cars at 20 Hz, 64 closed-loop clients. Each scenario runs ROUNDS times, alternating which
# server goes first (A B, B A, ...); every run starts its own server. Prints one line per run,
# then the medians and, per scenario, the ratios ours / Triton's of each round's pair: their
# median and range (p50 <= 0.9 and throughput >= 1.0 are the issue's targets), with each server's
# CPU per reply (/proc, its process tree) and the 1-minute load average.
#
#   benchmarks/bench_vs_triton.sh [--seconds S] [--rounds R] [--models DIR] [--max-batch N]
#                                 [--instances N] [--out results.jsonl]
#
# Needs a tritonserver (offboard/serving/tritonserver.py finds one; `make triton-venv` installs
# nvidia-pytriton's). On a shared 2-core machine the figures are noisy: compare only what one
# run printed, and look at the spread across rounds.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
SECONDS_PER=10 ROUNDS=2 MODELS=models/default MAX_BATCH=8 INSTANCES=1 OUT=""
while [ $# -gt 0 ]; do
  case "$1" in
    --seconds) SECONDS_PER=$2; shift 2 ;;
    --rounds) ROUNDS=$2; shift 2 ;;
    --models) MODELS=$2; shift 2 ;;
    --max-batch) MAX_BATCH=$2; shift 2 ;;
    --instances) INSTANCES=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
    *) echo "unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if ! "$PY" -c "from offboard.serving.tritonserver import find_tritonserver as f; print(f().source)"; then
  echo "bench_vs_triton: no tritonserver (make triton-venv); nothing to compare" >&2
  exit 3
fi
RESULTS=${OUT:-$(mktemp)}
: > "$RESULTS"
SCENARIOS=("1car --cars 1 --rate 20" "16cars --cars 16 --rate 20" "64closed --clients 64 --closed-loop")
for ((round = 0; round < ROUNDS; round++)); do
  for scenario in "${SCENARIOS[@]}"; do
    read -r name flags <<< "$scenario"
    servers=(offboard triton)
    [ $((round % 2)) -eq 1 ] && servers=(triton offboard)
    for server in "${servers[@]}"; do
      # shellcheck disable=SC2086
      line=$("$PY" -m offboard bench --server "$server" $flags --seconds "$SECONDS_PER" \
             --warmup 2 --models "$MODELS" --max-batch "$MAX_BATCH" --instances "$INSTANCES" \
             --no-progress --json)
      load=$(cut -d' ' -f1 /proc/loadavg)
      echo "{\"round\": $round, \"scenario\": \"$name\", \"server\": \"$server\", \"load\": $load, \"result\": $line}" \
        | tee -a "$RESULTS"
    done
  done
done
"$PY" - "$RESULTS" <<'EOF'
import json, statistics, sys
rows = [json.loads(line) for line in open(sys.argv[1])]
def values(scenario, server, key):
    return [r["result"][key] for r in rows if r["scenario"] == scenario
            and r["server"] == server and r["result"].get(key) is not None]
def median(scenario, server, key):
    v = values(scenario, server, key)
    return round(statistics.median(v), 3) if v else None
def pair_ratios(scenario, key):
    """ours / Triton's within each round (the two runs next to each other in time)."""
    out = []
    for round_ in sorted({r["round"] for r in rows}):
        got = {r["server"]: r["result"].get(key) for r in rows
               if r["scenario"] == scenario and r["round"] == round_}
        if got.get("offboard") and got.get("triton"):
            out.append(got["offboard"] / got["triton"])
    return out
print(f"{'scenario':<10} {'server':<9} {'p50 ms':>8} {'p99 ms':>8} {'req/s':>8} {'errors':>6} "
      f"{'mean batch':>10} {'CPU ms/reply':>12} {'client CPU':>10}")
for scenario in dict.fromkeys(r["scenario"] for r in rows):
    for server in ("offboard", "triton"):
        errors = sum(r["result"]["errors"] for r in rows if r["scenario"] == scenario
                     and r["server"] == server)
        print(f"{scenario:<10} {server:<9} {median(scenario, server, 'p50_ms')!s:>8} "
              f"{median(scenario, server, 'p99_ms')!s:>8} "
              f"{median(scenario, server, 'throughput_rps')!s:>8} {errors:>6} "
              f"{median(scenario, server, 'mean_batch')!s:>10} "
              f"{median(scenario, server, 'server_cpu_ms_per_reply')!s:>12} "
              f"{median(scenario, server, 'client_cpu_ms_per_reply')!s:>10}")
    parts = []
    for key, label in (("p50_ms", "p50"), ("p99_ms", "p99"), ("throughput_rps", "throughput"),
                       ("server_cpu_ms_per_reply", "CPU/reply")):
        ratios = pair_ratios(scenario, key)
        if ratios:
            parts.append(f"{label} {statistics.median(ratios):.2f}x "
                         f"({min(ratios):.2f}-{max(ratios):.2f})")
    loads = [r["load"] for r in rows if r["scenario"] == scenario]
    print(f"{scenario:<10} ours / Triton's, median of the per-round pairs (range): "
          + ", ".join(parts) + f"; load {min(loads):.1f}-{max(loads):.1f}")
EOF
