#!/bin/bash
# issue 17, the HTTP check again with the service's following (settings fixed 2026-12-22 14:55 UTC, before the run;
# code: /work/snap-b95fe1a (first 7cae0af; moved before the run to the reviewed commit, no setting changed), the commit that makes the service's traversal read each user's latest model at every
# round's end). The same command as simulate-defaults-s0 (queue_rest.sh), except that the scripted users give 228
# labels before the traversal and 6 after each of its stages while it runs (--stage-labels 6): at most 300 a user
# with 12 stages, the experiments' share of on-policy labels (960 of 4,000, 24 %). One in five of every user's
# queries is its held-out set's, never trained on, in both runs. Runs after queue_rest.sh (N = 100), before issue 19's
# grow.sh (which waits for this script). simulate starts over when killed; a JSON in docs/runs/issue17 is skipped.
SNAP=b95fe1a
cd /work/main
# (/tmp/hold-queues: a session holds the queue while its test suite runs alone; the file does not outlive the machine)
while pgrep -f "issue17/queue_rest.sh" > /dev/null || [ -f /tmp/hold-queues ]; do sleep 20; done
export PYTHONPATH=/work/snap-$SNAP OMP_NUM_THREADS=1
OUT=docs/runs/issue17/simulate-follow-s0.json
if [ ! -f $OUT ]; then
  d=runs/i17simf; rm -rf $d; mkdir -p $d
  export CURRIPO_DATA_DIR=/work/main/$d/data CURRIPO_PORT=8127 CURRIPO_ADMIN_TOKEN=i17-simf-token
  (cd /work/snap-$SNAP && exec /work/main/.venv/bin/curripo serve) > $d/serve.log 2>&1 &
  SERVE=$!
  for i in $(seq 180); do curl -sf http://127.0.0.1:8127/health > /dev/null && break; sleep 1; done
  (cd /work/snap-$SNAP && nice -n 10 /work/main/.venv/bin/curripo simulate --url http://127.0.0.1:8127 \
    --admin-token i17-simf-token --users 12 --targets 0.5:4.5 --labels 228 --stage-labels 6 --seed 0 \
    --budget 4800000 --stage-steps 400000 --out /work/main/$d/sim.json) \
    > $d/simulate.txt 2> $d/simulate.log && cp $d/sim.json $OUT && echo "done $OUT $(date -u +%H:%M)"
  kill $SERVE; wait $SERVE
fi
echo FOLLOW_DONE
