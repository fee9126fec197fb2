"""The mock robot's view of the PyBullet world: the virtual camera and the boards it sees
(the world itself is :mod:`policies.world`, shared with the PyBullet training env).

Imports pybullet: never imported by the on-robot path.
"""
