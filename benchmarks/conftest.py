"""Benchmarks run with one torch thread, deliberately: on this 2-core machine small-network steps were seen
to run 30-60x slower with two threads when another process is busy. Set LEXALM_BENCH_THREADS to compare."""

import os
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
torch.set_num_threads(int(os.environ.get("LEXALM_BENCH_THREADS", "1")))
