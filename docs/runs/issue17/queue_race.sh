#!/bin/bash
# issue 17 part 3, candidate 2: start_rule=race (seeds 3, 4 fixed before running; on_empty=closest as the service)
cd /work/main
for s in 3 4; do
  OMP_NUM_THREADS=1 .venv/bin/curripo run --task hc-1d --users 12 --feedback oracle --method curripo --seed $s \
      --profile quick --out runs/i17 --set on_empty=closest --set start_rule=race --tag -race
done
echo QUEUE_DONE
