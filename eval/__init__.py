"""eval: the paper's experiment as independent runs, run locally or on Ray, with the paper's
figures, a results table and a check of the paper's claims. The experiment is a file,
eval/experiments/paper.yaml: its games, the paper's planners beside an ablation and the SB3
learners, and the seeds, each named there (one run per game, algorithm and seed).

    python -m eval paper --quick --out results/quick

Modules: :mod:`eval.configs` (config files, ``--set``), :mod:`eval.runs` (one run: plan, train,
score), :mod:`eval.sweep` (every run, locally or on Ray, resumed), :mod:`eval.files` (atomic writes,
the run CSVs and their checks), :mod:`eval.provenance` (versions, commit), :mod:`eval.reference`
(the games' reference rows), :mod:`eval.report` (figures, table, timing), :mod:`eval.claims`.
"""
