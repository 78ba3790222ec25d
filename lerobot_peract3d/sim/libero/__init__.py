"""The LIBERO world: LIBERO's BDDL kitchen scenes (LIBERO-Goal first) as a `sim.world.World`, with scripted experts.

Nothing of LIBERO is imported here: `install.ensure_libero()` configures it (no prompt, no download) and the
modules import it inside their functions.
"""
