#!/bin/bash
# issue 17: the rest of the check of queue_check.sh, seeds 1 and 2 (seed 0 ran there; seed 1's first run was
# cut off with the session of 2026-12-17 morning and starts over here, since runs/ is not kept). Same code
# (d3c1c90, /work/snap-d3c1c90), same settings, same order; the winner (-all) stands (winner.txt).
# Started 2026-12-17 ~12:25 UTC, one run at a time, niced so the test suite keeps its core.
cd /work/main
while pgrep -f "curripo run" > /dev/null; do sleep 10; done
export PYTHONPATH=/work/snap-d3c1c90 OMP_NUM_THREADS=1
R="nice -n 10 .venv/bin/curripo run --task hc-1d --users 12 --feedback oracle --profile quick --out runs/i17"
C="$R --method curripo-service"
W="--bank ensemble=5 --bank pairs_per_user=3040 --follow pairs_per_stage=80 --follow select=disagreement --set lcb_kappa=1 --set start_rule=race --tag -all"
for s in 1 2; do
  $C --seed $s $W
  $R --method rm --seed $s --bank pairs_per_user=3040 --follow pairs_per_stage=80 --tag -follow
  $R --method rm --seed $s
  $C --seed $s
done
echo QUEUE_DONE
