"""`aifpong bench`: the speed of every hot path and the latency along the hierarchy.

- ``run``: the command, the level-0 figures (MuJoCo, the physics core, the camera, the
  bus loop) and the one run that gathers every section;
- ``common``: what the sections share (services on a router, recorded messages replayed
  through a core);
- one module per section: ``vision``, ``discrete``, ``continuous``, ``proprio``,
  ``sensory``, ``intero`` and ``hierarchy`` (the latency along the hierarchy in real time).

The package imports none of them: each is loaded when the bench or a test names it.
"""
