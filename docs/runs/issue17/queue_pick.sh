#!/bin/bash
# issue 17, the next candidate for the HTTP check: TraversalConfig.pick = "uncovered" (covered users' reuses give way to
# on_empty's choice) against the paper's pick. Settings fixed 2026-12-22 18:05 UTC, before any run; code: the snapshot
# /work/snap-$SNAP. The command is simulate-follow-s0's (queue_follow.sh: 12 oracle users at 0.5-4.5 m/s, 228 labels
# before the traversal and 6 after each stage, 4.8M env steps in 400K stages, the service's defaults), on the
# choosing seeds 3 and 4 for both rules. The rule, fixed now: "uncovered" is chosen if its mean W_util over seeds 3
# and 4 is higher than the paper pick's; only then the check runs on seed 0, for both rules on this snapshot (the
# existing seed-0 run is of an older commit). Runs after N = 100 (queue_rest.sh), before issue 19's grow.sh (which
# waits for this script). simulate starts over when killed; a JSON already in docs/runs/issue17 is skipped.
SNAP=62a0369
cd /work/main
[ -d /work/snap-$SNAP ] || git worktree add --detach /work/snap-$SNAP $SNAP
# (/tmp/hold-queues: a session holds the queue while its test suite runs alone; the file does not outlive the machine)
while pgrep -f "issue17/queue_rest.sh|issue17/queue_follow.sh" > /dev/null || [ -f /tmp/hold-queues ]; do sleep 20; done
export PYTHONPATH=/work/snap-$SNAP OMP_NUM_THREADS=1
D=docs/runs/issue17
one() {  # one <rule> <seed>
  local out=$D/simulate-pick-$1-s$2.json d=runs/i17pick-$1-s$2 extra=""
  [ -f $out ] && { echo "skip $out"; return; }
  [ "$1" = uncovered ] && extra="--set pick=uncovered"
  rm -rf $d; mkdir -p $d
  export CURRIPO_DATA_DIR=/work/main/$d/data CURRIPO_PORT=8128 CURRIPO_ADMIN_TOKEN=i17-pick-token
  (cd /work/snap-$SNAP && exec /work/main/.venv/bin/curripo serve) > $d/serve.log 2>&1 &
  local serve=$!
  for i in $(seq 180); do curl -sf http://127.0.0.1:8128/health > /dev/null && break; sleep 1; done
  (cd /work/snap-$SNAP && nice -n 10 /work/main/.venv/bin/curripo simulate --url http://127.0.0.1:8128 \
    --admin-token i17-pick-token --users 12 --targets 0.5:4.5 --labels 228 --stage-labels 6 --seed $2 \
    --budget 4800000 --stage-steps 400000 $extra --out /work/main/$d/sim.json) \
    > $d/simulate.txt 2> $d/simulate.log && cp $d/sim.json $out && echo "done $out $(date -u +%H:%M)"
  kill $serve; wait $serve
}
for s in 3 4; do one paper $s; one uncovered $s; done
chosen=$(.venv/bin/python - <<'PY'
import json
from pathlib import Path
D = Path("docs/runs/issue17")
try:
    w = {r: sum(json.loads((D / f"simulate-pick-{r}-s{s}.json").read_text())["W_util"] for s in (3, 4)) / 2
         for r in ("paper", "uncovered")}
except FileNotFoundError:
    print("missing")
else:
    print("uncovered" if w["uncovered"] > w["paper"] else "paper")
PY
)
echo "chosen on seeds 3 and 4: $chosen"
if [ "$chosen" = uncovered ]; then one paper 0; one uncovered 0; fi
echo PICK_DONE
