"""Test-session set-up.

MuJoCo fixes its OpenGL backend when it is first imported, and some test modules import
``mujoco`` directly at collection time; choosing the headless backend here, before any of them,
gives every test the same order a user's ``import dfsb.plant`` gives (``dfsb.plant.gl``).
"""

from dfsb.plant import gl

gl.choose_backend()
