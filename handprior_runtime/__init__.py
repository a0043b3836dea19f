"""handprior: real-time hand motion completion for full-body motion.

One subpackage per stage (docs/architecture.md draws the data flow):

- ``core``: the representation: rotations, the template skeleton, kinematics,
  BVH, retargeting, interpolation, body and hand features, the constants;
- ``data``: hand anatomy, synthetic hands, the data build, training windows;
- ``model``: the KCCA diffusion prior, its schedule, losses, checkpoints and
  training (one ``TrainConfig``);
- ``engine``: session options, samplers, backends, streaming sessions,
  continuous batching, whole-clip completion;
- ``eval``: metrics, baselines and ``handprior eval``, one module per stage;
- ``integrations``: bridges such as the VMC protocol.

``cli`` is the ``handprior`` command; the service lives in ``server/`` and
imports as ``handprior_server``.
"""

__version__ = "0.1.0"
