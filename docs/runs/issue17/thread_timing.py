"""The 500-model bank's matmuls (N = 100 x 5 members, 32x2 MLPs, a batch of 2,000 steps each), forward and
backward, on 1 and 2 torch threads (issue 17's N = 100 run; 2026-12-22, the queue paused: 0.633 s and 0.441 s a step,
1.44x). Run: python docs/runs/issue17/thread_timing.py 1; python docs/runs/issue17/thread_timing.py 2"""

import sys
import time

import torch

torch.set_num_threads(int(sys.argv[1]))
torch.manual_seed(0)
R, B = 500, 2000
x = torch.randn(R, B, 23)
w1 = torch.randn(R, 23, 32, requires_grad=True)
w2 = torch.randn(R, 32, 32, requires_grad=True)
w3 = torch.randn(R, 32, 1, requires_grad=True)


def step():
    h = torch.relu(torch.bmm(x, w1))
    h = torch.relu(torch.bmm(h, w2))
    y = torch.bmm(h, w3).sum()
    y.backward()


for _ in range(2):
    step()
t = time.perf_counter()
for _ in range(10):
    step()
print(sys.argv[1], "threads:", round((time.perf_counter() - t) / 10, 4), "s/step")
