"""Fixtures of the training tests."""

import torch

# One intra-op thread: these tests run many tiny models, for which more threads only add OpenMP spin-waiting
# (on a loaded 2-core machine that made the suite several times slower).
torch.set_num_threads(1)
