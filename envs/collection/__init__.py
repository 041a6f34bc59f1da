"""The data collection behind ``python -m envs.collect`` (the entry point, which re-exports the
public names): ``config``, ``protocols``, ``branches``, ``planning``, ``episodes``, ``runner``
and ``cli``; see ``envs.collect`` for the protocols and commands."""
