"""herd's browser viewer: a viser front end over a headless MuJoCo simulation.

Two layers, after mjviser:

* :mod:`app.scene` turns an ``MjModel``/``MjData`` into viser scene nodes and nothing else
  (no threads, no GUI, no knowledge of herd's training core);
* :mod:`app.viewer` owns the loop: one simulation thread that owns ``MjData``, paces the
  user's step callback to real time and pushes frames to the scene; GUI callbacks only
  enqueue commands for that thread.

``run_viewer.py`` at the repository root is the thin command line over both.
"""
