# Hyperparameters for `python -m train --algo qcp --env qcp/DoorPassing-v1 --config train_qcp_door`
# (a flat mapping: every key is a keyword argument of baselines.make_agent; --set overrides them).
# The door's settings of the paper experiment (eval/experiments/paper.yaml, games.door), with
# half its simulations per search for a quicker first run.
policy_steps: 14         # T: the optimal crossing takes 11.2 team steps (docs/envs.md)
n_simulations: 16
learning:
  samples: tree            # every expanded edge of every search teaches Q-hat
lambda_0: 0.5
eps_admissible: 0.2      # the paper's 0.3 keeps more states with the literal bar (docs/algorithm.md)
admission:
  random_admission: each   # each inadmissible action admitted w.p. eps_admissible
  threshold: max           # the paper's lambda * max Q-hat: Q-hat is flat on the door's own data
  prune_from: success      # every action admitted until the data holds a success (docs/algorithm.md)
# the paper's approximator instead of the default MLP: --set policy=GMMPolicy --set policy_kwargs.max_components=6
