#!/bin/bash
# 2026-12-22 04:50 UTC: the issue-21 k comparison moved ahead of the rest of the issue-17 check and of issue 19's
# queues (no setting of any run changed; only the order). Why: issue 21 waits on these three runs and the pool check
# alone (~1.5 h), while issue 17's remaining runs (N = 100, HTTP simulate, noisy trio) need more than this session
# anyway. The H-1D seed-2 combination run in progress is left to finish and its JSON copied as queue_rest.sh would.
cd /work/main
RUN=$1
while kill -0 $RUN 2> /dev/null; do sleep 20; done
f=runs/i17/h-1d-n12-oracle-curripo-service-all-s2-quick.json
[ -f $f ] && [ ! -f docs/runs/issue17/$(basename $f) ] && cp $f docs/runs/issue17/ && echo "done $(basename $f) $(date -u +%H:%M)"
docs/runs/issue21/queue_k.sh
# then the queues in their earlier order (each skips what is done and waits for the one before it)
nohup docs/runs/issue17/queue_rest.sh >> /tmp/rest.log 2>&1 &
sleep 2
nohup docs/runs/issue19/grow.sh >> /tmp/grow.log 2>&1 &
sleep 2
nohup docs/runs/issue19/queue_active.sh >> /tmp/active.log 2>&1 &
sleep 2
nohup docs/runs/issue20/queue.sh >> /tmp/queue20.log 2>&1 &
echo K_FIRST_DONE
