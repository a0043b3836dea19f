"""handprior: real-time hand motion completion for full-body motion.

Stages, one module each: ``rotations`` -> ``skeleton`` -> ``kinematics`` ->
``bvh`` -> ``retarget`` -> ``features`` -> ``synthetic_hands`` -> ``data_build``
-> ``model`` / ``diffusion`` / ``losses`` -> ``train`` -> ``samplers`` ->
``session`` / ``scheduler`` / ``backends`` -> ``complete``; ``server/`` serves it.
"""

__version__ = "0.1.0"
