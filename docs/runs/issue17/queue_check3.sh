#!/bin/bash
# issue 17: queue_check2.sh again (same code d3c1c90 in /work/snap-d3c1c90, same settings, same order, the
# winner -all fixed in winner.txt), cut off twice with its session. This time each finished run's JSON is
# copied into docs/runs/issue17 at once and a run whose JSON is already there is skipped, so a session that
# ends loses at most the run in progress. Started 2026-12-17 ~15:55 UTC, one run at a time, niced.
cd /work/main
while pgrep -f "curripo run" > /dev/null; do sleep 10; done
export PYTHONPATH=/work/snap-d3c1c90 OMP_NUM_THREADS=1
D=docs/runs/issue17
R="nice -n 10 .venv/bin/curripo run --task hc-1d --users 12 --feedback oracle --profile quick --out runs/i17"
C="$R --method curripo-service"
W="--bank ensemble=5 --bank pairs_per_user=3040 --follow pairs_per_stage=80 --follow select=disagreement --set lcb_kappa=1 --set start_rule=race --tag -all"
one() {  # one <results file name> <command...>
  local name=$1; shift
  [ -f $D/$name ] && { echo "skip $name"; return; }
  "$@" && cp runs/i17/$name $D/$name && echo "done $name $(date -u +%H:%M)"
}
for s in 1 2; do
  one hc-1d-n12-oracle-curripo-service-all-s$s-quick.json $C --seed $s $W
  one hc-1d-n12-oracle-rm-follow-s$s-quick.json $R --method rm --seed $s --bank pairs_per_user=3040 --follow pairs_per_stage=80 --tag -follow
  one hc-1d-n12-oracle-rm-s$s-quick.json $R --method rm --seed $s
  one hc-1d-n12-oracle-curripo-service-s$s-quick.json $C --seed $s
done
echo QUEUE_DONE
