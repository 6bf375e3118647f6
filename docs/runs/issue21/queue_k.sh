#!/bin/bash
# issue 21 part 1, settings fixed 2026-12-22 02:05 UTC before any run (code: the snapshot in SNAP_K, /work/snap-<it>):
#  1. TraversalConfig.parallel k = 1, 2, 4 on HC-1D, N = 12, oracle, seed 0, the quick profile, the paper's CurriPO
#     (method curripo), every stage and evaluation as a task on a local Ray of this machine's 2 CPUs (--compute ray).
#     Read: W_util / W_nash / W_egal, env steps, wall time, rounds (the critical path in stages); k_table.py prints
#     the table and the projection for k nodes from the measured stage times (a projection, not a measurement).
#  2. The HC-1D paper pool rebuilt from its MANIFEST command with its policy batches on Ray, compared array for
#     array with the shipped pool (pool_check.py).
# (SNAP_K moved before any run: f142bb3 -> e26cba6 at 02:13 (the review's fixes: a stage on Ray runs on one env
# thread, which the wall times read) -> b76d4f0 at 02:42 (Ray tasks import the snapshot's code, not the working
# directory's) -> c48d490 at 03:14 (results come back writable; no number changes).) One heavy job at a time: runs after issue 17's and issue 19's queues, before issue 20's (which waits
# for this one).
SNAP=$(cat /work/main/docs/runs/issue21/SNAP_K)
cd /work/main
while pgrep -f "queue_check3.sh|issue17/queue_rest.sh|issue19/grow.sh|issue19/queue_active.sh" > /dev/null; do sleep 20; done
export PYTHONPATH=/work/snap-$SNAP OMP_NUM_THREADS=1
D=docs/runs/issue21
for k in 1 2 4; do
  name=hc-1d-n12-oracle-curripo-k$k-s0-quick.json
  [ -f $D/$name ] && { echo "skip $name"; continue; }
  nice -n 10 .venv/bin/curripo run --task hc-1d --users 12 --feedback oracle --seed 0 --profile quick --method curripo \
    --compute ray --set parallel=$k --tag -k$k --out runs/i21 && cp runs/i21/$name $D/$name && echo "done $name $(date -u +%H:%M)"
done
if [ ! -f $D/pool-ray-hc-1d-paper.json ]; then
  rm -rf runs/pool-ray && nice -n 10 .venv/bin/curripo pool build --task hc-1d --profile paper --force --compute ray \
    --data-dir runs/pool-ray --json > runs/pool-ray-build.json && \
    nice -n 10 .venv/bin/python $D/pool_check.py runs/pool-ray > $D/pool-ray-hc-1d-paper.json && echo "done pool $(date -u +%H:%M)"
fi
echo QUEUE_K_DONE
