#!/bin/bash
# issue 20 part 5: the settings of PLAN.md, from the code snapshot named there. Waits for the issue-17 queue.
SNAP=$(cat /work/main/docs/runs/issue20/SNAP)
cd /work/main
while pgrep -f "queue_check3.sh|issue17/queue_rest.sh|issue19/grow.sh|issue19/queue_active.sh|issue21/queue_k.sh" > /dev/null; do sleep 20; done  # (2026-12-22: and issue 21's k runs)
export PYTHONPATH=/work/snap-$SNAP OMP_NUM_THREADS=1
.venv/bin/python scripts/carry.py restore --done i20=docs/runs/issue20  # (2026-12-22) what an earlier session carried
D=docs/runs/issue20
one() {  # one <task> <profile> <method>
  local name=$1-n12-oracle-$3-s0-$2.json
  [ -f $D/$name ] && { echo "skip $name"; return; }
  nice -n 10 .venv/bin/curripo run --task $1 --users 12 --feedback oracle --seed 0 --profile $2 --method $3 \
    --out runs/i20 && cp runs/i20/$name $D/$name && echo "done $name $(date -u +%H:%M)"
}
for m in rm rm-rnd vpl curripo curripo-service ipl cpl; do one hc-1d quick $m; done
for t in h-1d hc-2d h-2d; do
  for m in rm rm-rnd vpl curripo curripo-service ipl cpl; do one $t quick-third $m; done
done
echo QUEUE_DONE
