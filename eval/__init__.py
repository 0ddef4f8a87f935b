"""eval: the paper's experiment (3 games x 4 planners x 10 seeds) as independent runs, run locally
or on Ray, with the paper's figures, a results table and a check of the paper's claims.

    python -m eval paper --quick --out results/quick

Modules: :mod:`eval.configs` (config files, ``--set``), :mod:`eval.runs` (one run: plan, train,
score), :mod:`eval.sweep` (every run, locally or on Ray, resumed), :mod:`eval.files` (atomic writes,
the run CSVs and their checks), :mod:`eval.provenance` (versions, commit), :mod:`eval.reference`
(the games' reference rows), :mod:`eval.report` (figures, table, timing), :mod:`eval.claims`.
"""
