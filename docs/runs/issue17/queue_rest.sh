#!/bin/bash
# issue 17, the rest of the check (settings fixed 2026-12-18 23:35 UTC, before any run; code: the snapshot named in
# SNAP_REST, /work/snap-<it>, which has the new service defaults). One run at a time, niced; each finished JSON is
# copied into docs/runs/issue17 at once and a run whose JSON is there is skipped; `curripo run` resumes by stage and
# by user, simulate starts over.
#  - H-1D, seeds 0, 1, 2: the frozen RM, the following RM and the combination (-all: the setting of the HC-1D check)
#  - HC-1D with B-Pref noisy teachers, seed 0: the same three
#  - HC-1D N = 100, seed 0: the combination (RM at N = 100 is docs/runs/n100/, its PPO settings unchanged)
#  - over HTTP: `curripo serve` with its (new) defaults and `curripo simulate`, 12 users at 0.5-4.5 m/s, 300 oracle
#    labels each, a traversal of 4.8M env steps in 400K stages (the quick profile's budgets), seed 0
# Runs right after this session's HC-1D check queue, before issue 19's and issue 20's queues (the issues' order).
SNAP=$(cat /work/main/docs/runs/issue17/SNAP_REST)
cd /work/main
while pgrep -f "queue_check3.sh" > /dev/null; do sleep 20; done
export PYTHONPATH=/work/snap-$SNAP OMP_NUM_THREADS=1
D=docs/runs/issue17
W="--bank ensemble=5 --bank pairs_per_user=3040 --follow pairs_per_stage=80 --follow select=disagreement --set lcb_kappa=1 --set start_rule=race --tag -all"
F="--bank pairs_per_user=3040 --follow pairs_per_stage=80 --tag -follow"
one() {  # one <results file name> <curripo run arguments...>
  local name=$1; shift
  [ -f $D/$name ] && { echo "skip $name"; return; }
  nice -n 10 .venv/bin/curripo run --profile quick --out runs/i17 "$@" && cp runs/i17/$name $D/$name && echo "done $name $(date -u +%H:%M)"
}
for s in 0 1 2; do
  one h-1d-n12-oracle-curripo-service-all-s$s-quick.json --task h-1d --users 12 --feedback oracle --seed $s --method curripo-service $W
  one h-1d-n12-oracle-rm-follow-s$s-quick.json --task h-1d --users 12 --feedback oracle --seed $s --method rm $F
  one h-1d-n12-oracle-rm-s$s-quick.json --task h-1d --users 12 --feedback oracle --seed $s --method rm
done
one hc-1d-n12-noisy-curripo-service-all-s0-quick.json --task hc-1d --users 12 --feedback noisy --seed 0 --method curripo-service $W
one hc-1d-n12-noisy-rm-follow-s0-quick.json --task hc-1d --users 12 --feedback noisy --seed 0 --method rm $F
one hc-1d-n12-noisy-rm-s0-quick.json --task hc-1d --users 12 --feedback noisy --seed 0 --method rm
OUT=$D/simulate-defaults-s0.json
if [ ! -f $OUT ]; then
  d=runs/i17sim; rm -rf $d; mkdir -p $d
  export CURRIPO_DATA_DIR=/work/main/$d/data CURRIPO_PORT=8126 CURRIPO_ADMIN_TOKEN=i17-sim-token
  # (2026-12-22) serve starts in the snapshot's own directory, its data by absolute path: its supervisor starts
  # workers with `python -m app.cli`, which puts the working directory first on the import path, so from /work/main
  # the workers ran the main checkout's code, not the snapshot's (app/supervisor.py now passes -P)
  (cd /work/snap-$SNAP && exec /work/main/.venv/bin/curripo serve) > $d/serve.log 2>&1 &
  SERVE=$!
  for i in $(seq 180); do curl -sf http://127.0.0.1:8126/health > /dev/null && break; sleep 1; done
  nice -n 10 .venv/bin/curripo simulate --url http://127.0.0.1:8126 --admin-token i17-sim-token --users 12 \
    --targets 0.5:4.5 --labels 300 --seed 0 --budget 4800000 --stage-steps 400000 --out $d/sim.json \
    > $d/simulate.txt 2> $d/simulate.log && cp $d/sim.json $OUT && echo "done $OUT $(date -u +%H:%M)"
  kill $SERVE; wait $SERVE
fi
# (2026-12-22, fourth session) N = 100 with the check's settings needs about 2 h 45 min of one core (measured: its
# 500-model bank 38 min, then each stage's refit of 500 models about 9 min, 12 stages), more than a session leaves
# beside its tests, and a traversal's state (a 17 MB bank a stage) cannot be carried to the next session. It runs
# with both cores' threads (torch's matmuls: 1.44x measured, docs/runs/issue17/thread_timing.py), after the simulate run
# (the more certain to finish in a session; 2026-12-22 order), with nothing beside it; no setting changes (the thread count is no setting of the method).
# (2026-12-22, sixth session) its bank took about 44 min with two threads (stopped after it: PAUSES.txt); the twelve
# stages need about 2 h more, so it must start in a session's first minutes and run unpaused to the end.
OMP_NUM_THREADS=2 one hc-1d-n100-oracle-curripo-service-all-s0-quick.json --task hc-1d --users 100 --feedback oracle --seed 0 --method curripo-service $W
echo REST_DONE
