#!/bin/bash
# issue 19 part 2, onboarding measured over HTTP (settings fixed 2026-12-17 10:05, before the run; code 1fe4bf0):
# curripo serve (SQLite, the shipped HC-1D paper pool, serve's default lanes: 1 general + 1 short worker) and
# curripo simulate: 12 users at 0.5-4.5 m/s, 300 oracle labels each, a traversal of 1.2M steps (6 stages of 200K,
# the service's other defaults), then 3 users join at 1.25, 2.75, 4.0 m/s while a second traversal runs.
# (a first try at 10:06 gave up after sleep 20, before serve answered; nothing was created.)
# Ran beside the issue-17 check queue (one experiment on the other core): seconds are an upper bound.
cd /work/main
export PYTHONPATH=/work/snap-1fe4bf0 OMP_NUM_THREADS=1
export CURRIPO_DATA_DIR=runs/onboard/data CURRIPO_PORT=8123 CURRIPO_ADMIN_TOKEN=onboard-bench-token
.venv/bin/curripo serve > runs/onboard/serve.log 2>&1 &
SERVE=$!
for i in $(seq 120); do curl -sf http://127.0.0.1:8123/health > /dev/null && break; sleep 1; done
.venv/bin/curripo simulate --url http://127.0.0.1:8123 --admin-token onboard-bench-token --users 12 --targets 0.5:4.5 \
  --labels 300 --seed 0 --budget 1200000 --stage-steps 200000 --join 1.25,2.75,4.0 --out runs/onboard/sim-s0.json
kill $SERVE
echo DONE
