"""softrom.bench — the measurements behind ``softrom bench``.

One module per benchmark: :mod:`softrom.bench.fem` (the FEM step and its scaling with the
mesh size), :mod:`softrom.bench.store` (the artifact store's overhead),
:mod:`softrom.bench.pipeline` (a whole build from an empty store),
:mod:`softrom.bench.control` (the closed loops of TPWL + SCP and SSMR against their targets;
``paper_table1.json`` holds the paper's Table I) and :mod:`softrom.bench.real` (the prediction
baselines on a real robot's recordings). Every time is reported next to a baseline measured
in the same run. The click commands that print the reports live in
``softrom.pipeline.commands``; this room never imports the pipeline. Its ``__init__``
re-exports nothing.
"""
