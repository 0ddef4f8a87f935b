"""The intervals every table and claim of a run uses: confidence, and the percentile bootstrap's
resamples and fixed seed (the same CSVs always give the same numbers). A module of its own so that
eval.report (the tables) and eval.claims (the verdicts) share them without importing each other."""

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
