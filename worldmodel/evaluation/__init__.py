"""The parts of ``python -m worldmodel.evaluate`` (see :mod:`worldmodel.evaluate`):

- :mod:`worldmodel.evaluation.config`  ``EvalConfig`` (the CLI's options, declared once), the
  metric names, the ``Loaded`` checkpoint and ``PassResult`` records;
- :mod:`worldmodel.evaluation.windows` the evaluation windows: dataset, window sampling, what
  a model may see (ablations), rollouts, per-window scores, the figures' example windows;
- :mod:`worldmodel.evaluation.cache`   the per-pass result cache in ``OUT/partial``;
- :mod:`worldmodel.evaluation.report`  trial / run aggregation with t-intervals, the markdown
  tables and ``results.json`` / ``results.csv`` / ``per_step.csv``.

The figures are drawn by :mod:`worldmodel.plots`.
"""
