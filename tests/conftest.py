"""Test-session setup shared by every test module."""

# dfsb.plant picks a headless OpenGL backend for MuJoCo (dfsb.plant.gl) only if it is imported
# before mujoco; some test modules import mujoco directly, and pytest imports them all at
# collection, so import dfsb.plant first (as a user of the renderer would).
import dfsb.plant  # noqa: F401
