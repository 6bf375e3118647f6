#!/bin/bash
# 2026-12-22 05:15 UTC: the k = 1 run of queue_k.sh was paused (SIGSTOP) for 6.5 minutes while `make test` ran on an
# idle machine (04:58-05:04), so its wall time, which the projection's seconds per step come from, is not a
# measurement; its wake and welfare are (a pause changes no number). It is kept as
# hc-1d-n12-oracle-curripo-k1-s0-quick-paused.json and k = 1 runs again, unpaused, from a fresh directory, with the
# same code and settings (queue_k.sh's command). Then the queues in their earlier order, as k_first.sh would.
cd /work/main
while pgrep -f "issue21/queue_k.sh" > /dev/null; do sleep 20; done
SNAP=$(cat docs/runs/issue21/SNAP_K)
D=docs/runs/issue21
name=hc-1d-n12-oracle-curripo-k1-s0-quick.json
if [ ! -f $D/$name ]; then
  rm -rf runs/i21-k1again
  PYTHONPATH=/work/snap-$SNAP OMP_NUM_THREADS=1 nice -n 10 .venv/bin/curripo run --task hc-1d --users 12 --feedback oracle \
    --seed 0 --profile quick --method curripo --compute ray --set parallel=1 --tag -k1 --out runs/i21-k1again \
    && cp runs/i21-k1again/$name $D/$name && echo "done $name again $(date -u +%H:%M)"
fi
nohup docs/runs/issue17/queue_rest.sh >> /tmp/rest.log 2>&1 &
sleep 2
nohup docs/runs/issue19/grow.sh >> /tmp/grow.log 2>&1 &
sleep 2
nohup docs/runs/issue19/queue_active.sh >> /tmp/active.log 2>&1 &
sleep 2
nohup docs/runs/issue20/queue.sh >> /tmp/queue20.log 2>&1 &
echo K1_AGAIN_DONE
