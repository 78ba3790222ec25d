"""Prime robosuite's numba cache: run one world step in a throw-away process during set-up.

A process that JIT-compiles robosuite's numba functions for the first time gets partly unwritten renders; after
this has run once in a venv, the cache is warm for every later process.
"""

import numpy as np

from lerobot_peract3d.sim.drawer.world import CabinetWorld, draw_episode

if __name__ == "__main__":
    world = CabinetWorld(draw_episode(0))
    world.reset_episode(draw_episode(0))
    world.step(np.zeros(7))
    world.render_frames()
    world.close()
    print("[prime] robosuite numba cache is warm")
