# Hyperparameters for `python -m train --algo qcp --env qcp/DoorPassing-v0 --config train_qcp_door`
# (a flat mapping: every key is a keyword argument of baselines.make_agent; --set overrides them).
n_steps: 10
n_simulations: 16
lambda_0: 0.5
eps_admissible: 0.3
# the paper's approximator instead of the default MLP: --set policy=GMMPolicy --set policy_kwargs.max_components=6
