#!/bin/bash
# issue 17: the last choosing run, then the check (settings and the choosing rule fixed 2026-12-17 09:15,
# before any of these ran). Code at d3c1c90 (/work/snap-d3c1c90; the review mend of fdb9645, same results).
# 1. "-all" on seed 4 (its seed 3 ran in queue_cands2.sh).
# 2. The winner W between -follow-race and -all: the higher mean W_util over the choosing seeds 3 and 4
#    (written to runs/i17/winner.txt before the check starts).
# 3. The check, HC-1D N=12 oracle quick, seeds 0, 1, 2, one run at a time: W, the following RM, the frozen RM,
#    the service's rule as it is (closest).
cd /work/main
while pgrep -f "curripo run" > /dev/null; do sleep 10; done
export PYTHONPATH=/work/snap-d3c1c90 OMP_NUM_THREADS=1
R=".venv/bin/curripo run --task hc-1d --users 12 --feedback oracle --profile quick --out runs/i17"
C="$R --method curripo-service"
FOLLOW_RACE="--bank pairs_per_user=3040 --follow pairs_per_stage=80 --set start_rule=race --tag -follow-race"
ALL="--bank ensemble=5 --bank pairs_per_user=3040 --follow pairs_per_stage=80 --follow select=disagreement --set lcb_kappa=1 --set start_rule=race --tag -all"
$C --seed 4 $ALL
mean() { python3 -c "import json,sys; print(sum(json.load(open(f))['W_util'] for f in sys.argv[1:])/len(sys.argv[1:]))" "$@"; }
D=docs/runs/issue17; P=hc-1d-n12-oracle-curripo-service
FR=$(mean $D/$P-follow-race-s3-quick.json $D/$P-follow-race-s4-quick.json)
AL=$(mean $D/$P-all-s3-quick.json runs/i17/$P-all-s4-quick.json)
if python3 -c "import sys; sys.exit(0 if float('$AL') > float('$FR') else 1)"; then W="$ALL"; else W="$FOLLOW_RACE"; fi
echo "follow-race $FR all $AL -> $W" | tee runs/i17/winner.txt
for s in 0 1 2; do
  $C --seed $s $W
  $R --method rm --seed $s --bank pairs_per_user=3040 --follow pairs_per_stage=80 --tag -follow
  $R --method rm --seed $s
  $C --seed $s
done
echo QUEUE_DONE
