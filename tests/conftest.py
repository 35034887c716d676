import os

# Offscreen MuJoCo rendering on a machine without a display.
os.environ.setdefault("MUJOCO_GL", "egl")
# Never reach a model hub from a test.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

# Tests use tiny networks; one intra-op thread per process avoids oversubscribing a
# two-core machine (several torch threads fighting over two cores are many times slower).
os.environ.setdefault("OMP_NUM_THREADS", "1")
try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # the scenes tests do not need torch
    pass
