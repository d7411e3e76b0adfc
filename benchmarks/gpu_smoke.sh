#!/usr/bin/env bash
# A GPU smoke test, fit for a 10-minute run on a machine with an NVIDIA GPU and a CUDA build of
# JAX (pip install -U "jax[cuda12]" -e ".[minatar]"): the devices JAX finds, then a short
# `cartpole` run of 16 seeds and a short `minatar` run of 8 seeds, each printing its device and
# its SPS (seed-steps per second, summary.json's "sps").
#
#   bash benchmarks/gpu_smoke.sh [OUT]     # OUT: the run folders (default: a temporary folder)
set -euo pipefail
out="${1:-$(mktemp -d)}"
python - <<'PY'
import jax
print(f"jax {jax.__version__}: backend {jax.default_backend()}, devices {jax.devices()}")
PY
run() {
  local name="$1"; shift
  jaxdqn train "$@" --out "$out/$name" 2>/dev/null | tail -2
  python - "$out/$name/summary.json" "$name" <<'PY'
import json, sys
import jax
summary = json.load(open(sys.argv[1]))
print(f"{sys.argv[2]}: {summary['num_seeds']} seeds x {summary['total_steps']:,} steps on {jax.devices()[0].device_kind}: "
      f"{summary['sps']:,.0f} SPS, wall {summary['wall_s']:.1f} s, acting on the {summary['acting']}")
PY
}
run cartpole-16 --preset cartpole --num-seeds 16 --total-steps 50000 --loop.eval-episodes 2
run minatar-8 --preset minatar --num-seeds 8 --total-steps 30000 --replay.capacity 30000 --loop.eval-episodes 2
