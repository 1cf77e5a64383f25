#!/usr/bin/env bash
# The GPU figures of the ensembles (docs/performance.md, docs/notes/results.md "Ensembles"): one GPU,
# float64 (the seed scenes' build on CUDA), from the repository root with warpdem importable, in
# about 13 minutes (three parts, below, each within one 10-minute command).  Settled packings (.npz of scenes/deposit.py) in $PACKINGS/slab and $PACKINGS/3d
# (`benchmarks/deposit_packings.py` makes them on the CPU; else the benchmark deposits 4 on the device
# first, a minute or more each); JSON and text results
# in $RESULTS.  PART=curve (the slab's curve both ways), PART=profile (the 3-D case and the Nsight
# Compute profile of the persistent kernel) or PART=e2e (the end-to-end rows and the liquefaction column)
# runs one part, in about 5 minutes each; PART=all (default) all three.
set -u
PACKINGS=${PACKINGS:-runs/devcache}
RESULTS=${RESULTS:-runs/ensemble-gpu}
mkdir -p "$RESULTS"
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv
B="python3 benchmarks/ensemble.py --device cuda:0 --precision float64"
files() { ls "$PACKINGS/$1"/*.npz >/dev/null 2>&1 && echo --packing-files "$PACKINGS/$1"/*.npz; }
PART=${PART:-all}
if [ "$PART" = curve ] || [ "$PART" = all ]; then
# the curve: world-steps/s against M, launched wide (every operation over (world, index)), with the
# kernels of the wide step at M = 1024 by time
timeout 330 $B --kernel wide --worlds 64 256 1024 4096 --steps 1000 --warmup 200 --wide-profile 1024 \
  $(files slab) --json "$RESULTS/slab-wide.json"
# the same worlds with the persistent kernel (a block of 64 threads per world) on the same card
timeout 180 $B --kernel persistent --block-dim 64 --worlds 1 64 256 1024 --steps 1000 --warmup 200 \
  $(files slab) --json "$RESULTS/slab-persistent.json"
fi
if [ "$PART" = e2e ] || [ "$PART" = all ]; then
# end to end: the scene's own runs of M worlds with their output frames (warpdem/frames.py) against the
# kernel's rate at the same M, both ways; the packings from $PACKINGS/cache (benchmarks/deposit_packings.py)
WARPDEM_CACHE="$PACKINGS/cache" timeout 360 $B --kernel persistent wide --block-dim 64 --worlds 16 256 --steps 1000 \
  --warmup 200 --end-to-end --duration 0.02 $(files slab) --json "$RESULTS/slab-e2e.json"
# the liquefaction column (1e4 beads, one world, captured graphs): the per-kernel profile, steps/s
timeout 120 $B --worlds --column --json "$RESULTS/column.json"
fi
if [ "$PART" = profile ] || [ "$PART" = all ]; then
# the 3-D case (343 beads, 125 cells), both ways
timeout 150 $B --case 3d --kernel wide persistent --block-dim 128 --worlds 64 256 --steps 300 --warmup 100 \
  $(files 3d) --json "$RESULTS/3d.json"
# Nsight Compute: one launch of the persistent kernel at M = 64 (what limits a block per world)
if command -v ncu >/dev/null; then
  timeout 150 ncu --target-processes all -k regex:persistent --launch-skip 1 -c 1 \
    --section SpeedOfLight --section LaunchStats --section Occupancy --section SchedulerStats \
    --section WarpStateStats --section InstructionStats --section MemoryWorkloadAnalysis \
    $B --kernel persistent --block-dim 64 --worlds 64 --steps 200 --warmup 200 $(files slab) \
    > "$RESULTS/ncu-persistent.txt" 2>&1
  tail -c 6000 "$RESULTS/ncu-persistent.txt"
fi
fi
ls -la "$RESULTS"
