#!/usr/bin/env bash
# The step's GPU figures of two checkouts side by side (docs/notes/results.md, "The seed case"): the seed
# slab's 1-s case (`seed_case.py`, captured graph and persistent kernel, N = 1 and 10, one and three
# contact lanes) and DEM throughput at 1M particles, for the working tree and for the checkout in $OLD
# (a source tree with warpdem/kernels and warpdem/scenes linked, or unset for this tree alone), the
# two alternating.  Both start from the packing file $SEED_PACKING (copied to each checkout's cache
# name when given); JSON results in $RESULTS.
set -u
RESULTS=${RESULTS:-runs/revisions-gpu}
mkdir -p "$RESULTS" && RESULTS=$(cd "$RESULTS" && pwd)
export WARPDEM_CACHE=${WARPDEM_CACHE:-/tmp/warpdem-cache}
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv || true
trees=("new=$PWD")
[ -n "${OLD:-}" ] && trees+=("old=$OLD")
place_packing() {  # the packing under the cache name the checkout in $1 looks it up by
  [ -n "${SEED_PACKING:-}" ] || return 0
  key=$(cd "$1" && PYTHONPATH=$1:${PYTHONPATH:-} python3 -c "from warpdem.scenes import seed_shaking as s; print(s.prepare_key(s.Params()))")
  mkdir -p "$(dirname "$key")" && cp -n "$(realpath "$SEED_PACKING")" "$key" && echo "packing for $1: $key"
}
for t in "${trees[@]}"; do place_packing "${t#*=}"; done
DEVICE=${DEVICE:-cuda:0}
S="benchmarks/seed_case.py --device $DEVICE --measure ${MEASURE:-0.01} --substeps 1 10"
for round in 1 2; do
  for t in "${trees[@]}"; do
    name=${t%%=*} tree=${t#*=}
    echo "== $name ($tree), round $round"
    (cd "$tree" && PYTHONPATH=$tree:${PYTHONPATH:-} timeout 150 python3 $S --step-kernel graph persistent --contact-lanes 1 3 \
      --json "$RESULTS/seed-$name-$round.json")
    [ $round = 1 ] && (cd "$tree" && PYTHONPATH=$tree:${PYTHONPATH:-} timeout 60 python3 benchmarks/dem_throughput.py \
      --device $DEVICE --sizes ${DEM_SIZE:-1048576} --json "$RESULTS/dem-$name.json")
  done
done
