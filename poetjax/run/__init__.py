"""The run library: everything ``poetjax.train`` and ``python -m experiments.{poet,rri,static,study}``
do, importable.

* ``presets``    method x preset -> config; run length, horizon, checkpoint period, method keys.
* ``flags``      the run options (argparse), their one definition.
* ``overrides``  ``--set FIELD=VALUE`` / ``--config FILE.json`` onto the options and the config.
* ``validate``   every option checked before any work (SystemExit naming field, value, range).
* ``resume``     planning: a new run's config.json, or a resumed one's checked against its own.
* ``rundir``     one run's files over its life (``RunDir``; names and readers: ``poetjax.runfiles``).
* ``processes``  devices, ``jax.distributed``, process 0's plan shared, the state's layout.
* ``loop``       the generation loop (records, progress, checkpoints, signals; ``Hooks``).
* ``session``    one run end to end: ``start(method, args, hooks, files)`` -> ``Trained``.
* ``train``      ``train(method, preset, seed, out, overrides, progress_fn)`` and the CLI's ``main``.
* ``study``      N seeds of every method, resumable, with its timing log (``study.json``).

The methods and optimisers it runs are ``poetjax.methods.METHODS`` and
``poetjax.optimizers.OPTIMIZERS``; the stand-in evaluation is ``poetjax.stand_in``.
Submodules are imported on demand (``from poetjax.run import presets``).
"""
