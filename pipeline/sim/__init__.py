"""The simulation layer: LIBERO's suites and tasks, the env wrapper, the scripted experts.

Importing this package fixes the offscreen GL platform before anything below imports MuJoCo or
robosuite (both choose their GL backend from ``MUJOCO_GL`` when first imported): EGL unless the
environment says otherwise, with PyOpenGL on the same platform.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
