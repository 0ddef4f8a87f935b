# The paper's experiment (Sec. IV, Figs. 2-4): 3 games x the paper's 4 planners (Q-CP twice: with
# the MLP ensemble, `qcp`, and with the paper's own Gaussian Mixture Regression, `qcp-paper`), the
# Q-hat = 0 ablation and the SB3 learners, on 20 evaluation seeds, with each game's exact optimum
# (or stated reference) beside them.
#
#   python -m eval paper --out results/            # this file as it is: the run of record
#   python -m eval paper --seed-set tuning ...     # the same on the tuning seeds
#   python -m eval paper --quick --out results/q   # with the `quick:` section merged over it
#   python -m eval paper --all ...                 # adds `extra_algorithms` (none here) when registered
#
# Hyperparameters of one (game, algorithm) are merged from these layers, later wins:
#   defaults.all, defaults.<kind>, defaults.<algo>, games.<g>.all, games.<g>.<kind>, games.<g>.<algo>
# where <kind> is `kinds.<algo>` (planner when not listed). Everything in a layer is passed to
# baselines.make_agent(algo, env, seed=..., **hyperparameters) except the budget keys:
#   iterations               number of iterations (planners) / logging windows (learners)
#   timesteps_per_iteration  env steps per iteration; default: the built planner's `policy_steps` (T)
#   timesteps                an explicit total budget (overrides the two above)
# A new algorithm enters with `baselines.register(...)` and, if it is not a planner, one line in
# `kinds:` (and a layer under `defaults:` with its budget and hyperparameters).
#
# Budgets: the paper's iteration counts (49 / 5 / 29) with 32 simulations per search for the planners;
# the learners' budgets are env steps (below), not matched in compute: the figures of reward against
# CPU seconds carry the compute comparison (docs/benchmark.md, "Budgets"). The record of 4a41452
# (480 runs without qcp-paper) took 1 h 20 min on a 2-core machine (docs/benchmark.md, "The run of record").

experiment: paper
# Two disjoint sets of seed indices. Seed k of a game is the same for every algorithm (paired: the
# same start states and evaluation episodes). Every setting below was chosen on tuning seeds
# (scripts/settings_sweep.py refuses evaluation seeds); the run of record uses only evaluation
# seeds, and what they give is reported as it comes (docs/benchmark.md, "Seeds").
seeds:
  # 0-9 were the run of record until 2026-12-17 and 10-19 were swept: both tuned on; 100-119 and
  # 200-219 were the evaluation sets of the records of 4a41452 and 04a6e3f, spent
  # (docs/results/seed_sets.json): they tune now
  tuning: 0-19,100-119,200-219
  evaluation: 300-319     # a fresh set, never run: the next record's
seed_set: evaluation      # the set `eval paper` runs (--seed-set tuning for the other)
final_iterations: 5       # "final reward" = mean normalized reward over the last 5 iterations
eval_episodes: 10         # greedy episodes of the final policy (success by predict; 0 = skip)
plan_episodes: 5          # episodes acted by a planner's searches (success by plan; default: eval_episodes)
reference: optimal        # each game's reference row: the exact optimum (value iteration, eval/reference.py)
# qcp: Q-CP with the MLP ensemble (the headline claims); qcp-paper: Q-CP read literally, GMR Q-hat at
# the paper's K (its claims in a second table); qcp-q0: Q-CP's search with Q-hat = 0 (ablation);
# dqn, ppo, ppo-shared: SB3 learners on env-step budgets
algorithms: [qcp, qcp-paper, td-search, vanilla-uct, random-uct, qcp-q0, dqn, ppo, ppo-shared]
extra_algorithms: []   # added by --all when registered in baselines

kinds:
  dqn: learner
  ppo: learner
  ppo-shared: learner

defaults:
  # Sec. IV-A: H=4, M=3, C=0.7, alpha=0.2, gamma=0.8 are the planners' defaults. The settings below
  # are written out whether or not they equal a class default (policy_steps: 5 here, 10 in the class;
  # n_simulations 32 in both): a run's spec_hash is its settings as written here, so a later change
  # of a class default cannot pass for the same run.
  planner:
    policy_steps: 5
    n_simulations: 32
    learning: {refit: step}   # Q-hat refit after every team step, as Alg. 1 refits within the iteration
  qcp:
    lambda_0: 0.5
    eps_admissible: 0.3
    admission: {lambda_schedule: quadratic}   # lambda_i = 1 - 0.5 / i^2 (docs/algorithm.md)
  learner:
    # A learner's "iteration" is a logging window of env steps. Budget: env steps, the same number
    # of windows as the planners' iterations, 1,000 steps each; not matched in CPU (the record of
    # 4a41452: DQN 70.7 CPU-s per CoopNav-3 run against Q-CP's 11.4, DQN 39.2 against 22.4 on the
    # door, every learner cheaper than Q-CP on the hand-over; docs/benchmark.md, "Budgets").
    # `log_every` is the learners' window (baselines/sb3.py); keep the two equal. Their other
    # hyperparameters are the registered (tuned) defaults of baselines/sb3.py.
    timesteps_per_iteration: 1000
    log_every: 1000

games:
  coopnav:
    env: qcp/CoopNav-3-v0
    label: CoopNav-3
    iterations: 49
    planner:
      policy_steps: 5
    qcp-paper: {policy_kwargs: {max_components: 5}}   # the paper's K
  handover:
    env: qcp/YoubotHandover-v0
    label: YoubotHandover
    iterations: 5
    plan_episodes: 2       # 100-step episodes: each costs up to 100 team searches (2: the issue's floor, to fit 20 seeds in ~2.5 h)
    # continuous joints: no exact DP; the stated reference is vanilla-UCT's untrained search at
    # 8x the experiment's simulations, on the first seed's evaluation episodes
    reference: {algo: vanilla-uct, seeds: 1, n_simulations: 256}
    planner:
      policy_steps: 10
      learning: {samples: tree}   # every expanded edge teaches Q-hat: 5 iterations give few executed steps
    qcp:
      # the searched episodes run 15-26 cells from Q-hat's data: an action whose afterstate lies
      # farther than 0.3 std from every fitted input is admitted, not pruned on extrapolation
      # (docs/algorithm.md, "Where Q-CP's searches lose the task"; tuning seeds 0-7)
      policy_kwargs: {support_radius: 0.3}
    qcp-paper: {policy_kwargs: {max_components: 5}}
  door:
    env: qcp/DoorPassing-v1
    label: DoorPassing
    iterations: 29
    planner:
      policy_steps: 14     # T: the optimal crossing takes ~11 team steps; shorter iterations rarely teach Q-hat its end
      learning: {samples: tree}   # every expanded edge of every search teaches Q-hat (docs/benchmark.md, "DoorPassing")
    qcp:
      # random_admission each: each inadmissible action admitted w.p. eps_A (docs/benchmark.md,
      # "DoorPassing"). threshold max: Q-hat is flat on the door's own data (values within 1 %),
      # and the paper's literal bar lambda * max Q-hat admits what the range bar pruned on noise;
      # eps_A = 0.2 (not 0.3) brings the last iterations under 0.45 of vanilla-UCT's states
      # (docs/algorithm.md, "Where Q-CP's searches lose the task"; tuning seeds 0-7)
      admission: {random_admission: each, threshold: max, prune_from: success}
      eps_admissible: 0.2
      # prune_from success: every action admitted until a robot's data holds a success. The runs
      # that never pass are those whose pruned searches never reach the crossing, so Q-hat learns
      # the shaping alone, and its roll-outs and teammate model keep the team in the trap
      # (docs/algorithm.md, "What loses the door's failing runs"; tuning seeds 0-19)
      # no executed n-step returns (learning.executed_returns): with the gate they bought +0.01 of
      # searched success on tuning seeds 0-19, so they went (docs/algorithm.md, "Executed n-step returns")
    qcp-paper: {policy_kwargs: {max_components: 6}}   # the paper's K for door passing

# --quick: the same pipeline, small enough for CI (2 seeds, 2-3 iterations, small searches).
quick:
  seeds: {tuning: 0-1, evaluation: 100-101}
  final_iterations: 2
  eval_episodes: 2
  plan_episodes: 2
  defaults:
    learner:
      timesteps_per_iteration: 200
      log_every: 200
  games:
    coopnav:
      iterations: 3
      planner: {policy_steps: 3, n_simulations: 4, rollout: {length: 4}}
    handover:
      iterations: 2
      planner: {policy_steps: 3, n_simulations: 3, rollout: {length: 4}}
      reference: {algo: vanilla-uct, seeds: 1, n_simulations: 24}
    door:
      iterations: 3
      planner: {policy_steps: 3, n_simulations: 4, rollout: {length: 4}}
