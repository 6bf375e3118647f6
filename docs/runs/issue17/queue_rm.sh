#!/bin/bash
# RM on the shipped pool for the issue-17 choosing seeds 3, 4 (the earlier RM s3 was on an older pool)
cd /work/main
export PYTHONPATH=/work/snap-91c51a3  # code at 91c51a3 (RM unchanged from the race runs, one model per user)
while pgrep -f queue_race.sh > /dev/null; do sleep 10; done
for s in 3 4; do
  OMP_NUM_THREADS=1 .venv/bin/curripo run --task hc-1d --users 12 --feedback oracle --method rm --seed $s \
      --profile quick --out runs/i17
done
echo QUEUE_DONE
