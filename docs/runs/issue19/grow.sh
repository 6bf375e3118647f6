#!/bin/bash
# issue 19 part 3, a wake that grows, measured over HTTP (settings fixed 2026-12-17 12:45, before any run; code
# 5791b18, /work/snap-5791b18): for seeds 0, 1, 2, a fresh `curripo serve` (SQLite, the shipped HC-1D paper pool,
# serve's default lanes) and `curripo simulate`: 12 users at 0.5-4.5 m/s, 300 oracle labels each, a traversal of
# 1.2M steps (stages of 200K, the service's other defaults); then 4 users join at 1.0, 2.5, 4.0 and 5.0 m/s (5.0:
# faster than anyone served), are onboarded, and the first wake is grown over all 16 (--grow: its own settings,
# its own 1.2M budget) and compared with a fresh 16-user traversal of the same settings.
# The claim checked: the grown wake serves the 4 new users within 10 % of the G the fresh one gives them
# (joined W_util, grown >= 0.9 x fresh), with fewer env steps (grown env_steps < fresh env_steps).
# Runs after the issue-17 queue (one heavy job at a time). A seed whose JSON exists is skipped (simulate is not
# resumable: a seed cut off starts over in a fresh data directory).
cd /work/main
# (2026-12-18: waits for the issue-17 check queue of this session, queue_check3.sh; nothing else changed)
while pgrep -f "queue_check3.sh|issue17/queue_rest.sh|issue17/queue_follow.sh|issue17/queue_pick.sh" > /dev/null || [ -f /tmp/hold-queues ]; do sleep 20; done  # (/tmp/hold-queues: a session holds the queue while its test suite runs alone)
export PYTHONPATH=/work/snap-5791b18 OMP_NUM_THREADS=1
for s in 0 1 2; do
  OUT=docs/runs/issue19/grow-sim-s$s.json
  [ -f $OUT ] && continue
  D=runs/grow/s$s; rm -rf $D; mkdir -p $D
  export CURRIPO_DATA_DIR=/work/main/$D/data CURRIPO_PORT=8124 CURRIPO_ADMIN_TOKEN=grow-bench-token
  # (2026-12-22) serve starts in the snapshot's own directory, its data by absolute path: its supervisor starts
  # workers with `python -m app.cli`, which puts the working directory first on the import path, so from /work/main
  # the workers ran the main checkout's code, not the snapshot's (app/supervisor.py now passes -P)
  (cd /work/snap-5791b18 && exec /work/main/.venv/bin/curripo serve) > $D/serve.log 2>&1 &
  SERVE=$!
  for i in $(seq 180); do curl -sf http://127.0.0.1:8124/health > /dev/null && break; sleep 1; done
  .venv/bin/curripo simulate --url http://127.0.0.1:8124 --admin-token grow-bench-token --users 12 --targets 0.5:4.5 \
    --labels 300 --seed $s --budget 1200000 --stage-steps 200000 --join 1.0,2.5,4.0,5.0 --grow --out $D/sim.json \
    > $D/simulate.txt 2> $D/simulate.log && cp $D/sim.json $OUT
  kill $SERVE; wait $SERVE
done
echo GROW_DONE
