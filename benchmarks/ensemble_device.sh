#!/usr/bin/env bash
# The GPU figures of docs/notes/results.md, "Ensembles" (one GPU, float64: the seed scenes' build on
# CUDA), from the repository root with warpdem importable.  Settled packings (.npz of scenes/deposit.py)
# in $PACKINGS/slab and $PACKINGS/3d if there are any (else the benchmark deposits 4 on the device
# first, a minute or more each); JSON results in $RESULTS.
set -u
PACKINGS=${PACKINGS:-runs/devcache}
RESULTS=${RESULTS:-runs/ensemble-gpu}
mkdir -p "$RESULTS"
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv
B="python3 benchmarks/ensemble.py --device cuda:0 --precision float64"
files() { ls "$PACKINGS/$1"/*.npz >/dev/null 2>&1 && echo --packing-files "$PACKINGS/$1"/*.npz; }
# the curve: world-steps/s against M, one world per block of 64 threads
timeout 250 $B --worlds 1 16 64 256 1024 4096 --block-dim 64 --steps 2000 \
  $(files slab) --json "$RESULTS/slab.json"
# the liquefaction column: one world, per-kernel profile and captured-graph steps/s
timeout 110 $B --worlds --column --column-steps 200 --json "$RESULTS/column.json"
# the block size at M = 1024
timeout 120 $B --worlds 1024 --block-dim 32 128 --steps 2000 \
  $(files slab) --json "$RESULTS/slab-blocks.json"
# the 3-D case (343 beads, 125 cells)
timeout 100 $B --case 3d --worlds 1 16 64 --block-dim 128 --steps 1000 \
  $(files 3d) --json "$RESULTS/3d.json"
