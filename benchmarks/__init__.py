"""Benchmarks of the project (the push-to-goal main job, speed and accuracy benchmarks).

Installed with the project, so each script imports the packages (and shared code in
``benchmarks.common``) without editing ``sys.path``; run them as
``python benchmarks/NAME.py`` or ``python -m benchmarks.NAME`` from anywhere.
"""
