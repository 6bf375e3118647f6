#!/bin/bash
# (the queue was stopped after its first run, ens5-race seed 3, to take the review fixes; queue_cands2.sh ran the rest)
# issue 17, candidates on the choosing seeds 3 and 4, settings fixed before any of them ran (2026-12-17 06:35):
# code at dce36d2 (/work/snap-dce36d2); HC-1D N=12 oracle quick; every traversal with the service's rule
# (on_empty closest); 4,000 labels per user wherever the models follow (3,040 pool pairs + 12 x 80)
cd /work/main
while pgrep -f "queue_race.sh|queue_rm.sh" > /dev/null; do sleep 10; done
export PYTHONPATH=/work/snap-dce36d2 OMP_NUM_THREADS=1
R=".venv/bin/curripo run --task hc-1d --users 12 --feedback oracle --profile quick --out runs/i17"
C="$R --method curripo-service"
for s in 3 4; do
  $C --seed $s --bank ensemble=5 --set lcb_kappa=1 --set start_rule=race --tag -ens5-race
done
for s in 3 4; do
  $C --seed $s --bank pairs_per_user=3040 --follow pairs_per_stage=80 --set start_rule=race --tag -follow-race
done
for s in 3 4; do
  $R --method rm --seed $s --bank pairs_per_user=3040 --follow pairs_per_stage=80 --tag -follow
done
for s in 3 4; do
  $C --seed $s --bank ensemble=5 --bank pairs_per_user=3040 --follow pairs_per_stage=80 --follow select=disagreement \
     --set lcb_kappa=1 --set start_rule=race --tag -all
done
echo QUEUE_DONE
