"""The trainer behind ``spots-train`` (``python -m worldmodel.train``), one module per idea:

- :mod:`~worldmodel.training.config`: ``RunConfig`` (the typed run config), ``TrainArgs``
  (the command line: its options plus ``--set``), the run's model;
- :mod:`~worldmodel.training.datasets`: the train / validation datasets, pose targets;
- :mod:`~worldmodel.training.sampler`: ``GlobalBatchSampler``, the seeded data order;
- :mod:`~worldmodel.training.ddp`: data-parallel setup, teardown, rank helpers;
- :mod:`~worldmodel.training.resume`: ``OUT/last`` and ``OUT/best``, the run folder's rules,
  the fingerprints that refuse a ``--resume`` on other data or settings;
- :mod:`~worldmodel.training.loop`: setup, epochs, validation, early stopping, summary;
- :mod:`~worldmodel.training.readout`: ``--fit-readout`` on a frozen model;
- :mod:`~worldmodel.training.cli`: ``main``.

``worldmodel.train`` re-exports the public names; import from there.
"""
