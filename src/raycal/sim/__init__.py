"""Simulated cameras, scenes, observations and images with exact ground truth (issue 3).

* :mod:`~raycal.sim.mirrors` — ray-traced catadioptric cameras (``catadioptric``): hyperboloid,
  paraboloid, cone, sphere in front of a pinhole or fisheye, any misalignment.
* :mod:`~raycal.sim.panomorph` — a panomorph-like lens (``panomorph``).
* :mod:`~raycal.sim.blobs` — local distortion blobs over any model (``blobs``).
* :mod:`~raycal.sim.poses` — board pose generators (hemispheres, rings, coverage, virtual plane).
* :mod:`~raycal.sim.stands` — 3-D test stands (multi-plane, spherical helix) and marker rendering.
* :mod:`~raycal.sim.observe` — observations with noise/outliers/partial views + truth sidecar.
* :mod:`~raycal.sim.render` — photometric rendering of chessboard/ChArUco/circle targets.
* :mod:`~raycal.sim.rays` — exact and noisy ray data sets.
* :mod:`~raycal.sim.presets` — the theses' cameras by name: ``camera(name)``, ``simulate(name)``.
"""
