import os

# Offscreen MuJoCo rendering on a machine without a display.
os.environ.setdefault("MUJOCO_GL", "egl")
# Never reach a model hub from a test.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
