"""The bottom layer every package imports down into, and which imports none of them.

- ``core.cli``: the dataclass CLI generator (one typed config per script, usage errors exit 2,
  Ctrl-C exits 130) used by every command-line entry point.
- ``core.io``: atomic file writes, sha256 checksums, JSON / CSV helpers.
- ``core.devices``: torch device parsing and validation (loads torch).
- ``core.pose``: the marker pose estimator (camera image -> object pose; loads torch).
- ``core.limits``: ``EnvLimits``, the simulated robot's dt, speeds, workspace, taxel limits.
- ``core.patches``: the hidden friction patch's names, grid cells and seen / unseen split.

Importing ``core``, ``core.cli``, ``core.io``, ``core.limits`` or ``core.patches`` loads
neither torch nor MuJoCo. The layering (``tests/test_imports.py`` enforces it)::

    benchmarks -> controller -> envs -> worldmodel -> core
"""
