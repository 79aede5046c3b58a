import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from dtlib.core import egl  # noqa: E402

egl.preload()  # tests create MuJoCo EGL contexts directly; load triton's LLVM first
