#!/usr/bin/env bash
# Submits the paper-scale reproduction grid as one Ray job: 13 tasks (4 Gym + 9 DMC) × 8 seeds ×
# 9 methods = 936 SerialRunner runs, each a Ray task, then the tandem experiments (Table 2) and the
# tables and plots. Rerunning the same command resumes: finished runs are skipped, unfinished ones
# continue from their last checkpoint (every 10k env steps).
#
#   RAY_ADDRESS=http://head:8265 OUT=/shared/avtd-paper docs/repro/submit_paper_grid.sh
#
# Every node needs this package installed (pip install -e .) and OUT on a shared file system.
# DEVICE=cuda GPUS_PER_RUN=0.2 puts five runs on each GPU.
set -euo pipefail
: "${RAY_ADDRESS:?set RAY_ADDRESS to the job-submission address of the cluster, e.g. http://head:8265}"
OUT=${OUT:-/shared/avtd-repro-paper}
DEVICE=${DEVICE:-cpu}
GPUS_PER_RUN=${GPUS_PER_RUN:-0}
exec ray job submit --address "$RAY_ADDRESS" -- \
  avtd-dist analyze repro --scale paper --backend ray --out "$OUT" --docs "$OUT/report" \
  --device "$DEVICE" --gpus-per-run "$GPUS_PER_RUN"
