#!/bin/bash
# issue 19 part 1, the measurement: queries that teach against uniform ones, over HTTP. Settings fixed 2026-12-18
# 22:40 UTC, before any run; the code is the snapshot named in SNAP_ACTIVE (/work/snap-<it>).
# Per seed 0, 1, 2: a fresh `curripo serve` (SQLite, the shipped HC-1D paper pool, serve's default lanes and
# settings) and `curripo simulate`: 12 oracle users at 0.5-4.5 m/s, labelling in rounds of 50 pairs with a training
# after each (so active queries are prepared again from each new model; uniform gets the same trainings), then a
# traversal of 1.2M env steps in stages of 200K (the service's other defaults), then every served policy driven.
# Runs per seed, cheapest first: uniform and active at 100, 300 and 1,000 labels a user, then uniform at 4,000
# (one training). Read: labels to reach 0.9 held-out accuracy, W_util served, serve regret; the target is 300
# active labels within 10 % of 4,000 uniform's W_util, and serve regret at most half of uniform's.
# After the issue-17 check and the issue-19 grow queue (one heavy job at a time). simulate does not resume: a run
# cut off starts over in a fresh data directory; a run whose JSON is in docs/runs/issue19 is skipped.
SNAP=$(cat /work/main/docs/runs/issue19/SNAP_ACTIVE)
cd /work/main
while pgrep -f "queue_check3.sh|issue17/queue_rest.sh|issue19/grow.sh" > /dev/null; do sleep 20; done
export PYTHONPATH=/work/snap-$SNAP OMP_NUM_THREADS=1
run() {  # run <strategy> <labels> <round> <seed>
  local out=docs/runs/issue19/active-$1-$2-s$4.json d=runs/active/$1-$2-s$4
  [ -f $out ] && { echo "skip $out"; return; }
  rm -rf $d; mkdir -p $d
  export CURRIPO_DATA_DIR=/work/main/$d/data CURRIPO_PORT=8125 CURRIPO_ADMIN_TOKEN=active-bench-token
  # (2026-12-22) serve starts in the snapshot's own directory, its data by absolute path: its supervisor starts
  # workers with `python -m app.cli`, which puts the working directory first on the import path, so from /work/main
  # the workers ran the main checkout's code, not the snapshot's (app/supervisor.py now passes -P)
  (cd /work/snap-$SNAP && exec /work/main/.venv/bin/curripo serve) > $d/serve.log 2>&1 &
  local serve=$!
  for i in $(seq 180); do curl -sf http://127.0.0.1:8125/health > /dev/null && break; sleep 1; done
  nice -n 10 .venv/bin/curripo simulate --url http://127.0.0.1:8125 --admin-token active-bench-token --users 12 \
    --targets 0.5:4.5 --labels $2 --round-labels $3 --query-strategy $1 --seed $4 --budget 1200000 \
    --stage-steps 200000 --out $d/sim.json > $d/simulate.txt 2> $d/simulate.log && cp $d/sim.json $out \
    && echo "done $out $(date -u +%H:%M)"
  kill $serve; wait $serve
}
for s in 0 1 2; do
  run uniform 100 50 $s; run active 100 50 $s
  run uniform 300 50 $s; run active 300 50 $s
  run uniform 1000 50 $s; run active 1000 50 $s
  run uniform 4000 0 $s
done
echo ACTIVE_DONE
