#!/bin/bash
# issue 17, candidates on the choosing seeds 3 and 4 (continued; settings as fixed at 06:35 in queue_cands.sh):
# code at fdb9645 (/work/snap-fdb9645: the review's fixes; a race with a following ruler stores the kept probe,
# refits keep each pair's fold). ens5-race seed 3 ran on dce36d2 (queue_cands.sh, killed after it), whose
# non-following paths are the same code.
cd /work/main
while pgrep -f "curripo run" > /dev/null; do sleep 10; done
export PYTHONPATH=/work/snap-fdb9645 OMP_NUM_THREADS=1
R=".venv/bin/curripo run --task hc-1d --users 12 --feedback oracle --profile quick --out runs/i17"
C="$R --method curripo-service"
$C --seed 4 --bank ensemble=5 --set lcb_kappa=1 --set start_rule=race --tag -ens5-race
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
