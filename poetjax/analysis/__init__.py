"""Analysis of run directories: the paper's measurements (§4, docs/spec.md §7).

One concept per module, all pure functions over saved arrays (numpy), except ``scoring`` (which
evaluates populations with an ``EvalFn``) and ``figures`` (matplotlib, Agg):

* ``diversity``     morphological diversity of individuals and populations (mean L1 distance).
* ``history``       the morphology history of a run (``morphologies.bin``, written by the runner).
* ``feature_maps``  (total leg length, total leg width) features and the quality-diversity grid.
* ``suites``        the generalisation suites (5 categories x 10 environments) and local suites.
* ``scoring``       a population's score in many environments in one batched call;
  ``score_store`` keeps those scores on disk, keyed by what determines them.
* ``stats``         Mann-Whitney U, Bonferroni correction, star notation.
* ``rundirs``       reading a run directory (config, metrics, final population, history).
* ``matching``      the matched generation window of a set of runs; the tracked pair's switch.
* ``suite_scores``  every run's scores in the global and local suites, kept in ``REPORT/scores``.
* ``figures``       the study's figures; ``report`` builds figures + report.md from run dirs.

Submodules are imported on demand (``from poetjax.analysis import diversity``) so that the runner's
history hook does not pull in matplotlib or the physics.
"""
