"""Unit tests run on small tensors, where one thread per pytest worker is fastest (with
`pytest -n 2` on two cores, two threads each would contend; measured 5-10x slower)."""

import torch

torch.set_num_threads(1)
