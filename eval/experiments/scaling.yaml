# The scaling experiment (issue 40): CoopNav with N = 2, 3, 4, 6 and 8 robots, the four planners
# and the parameter-shared PPO learner at the same per-robot search budget, 10 evaluation seeds a
# size. Does Q-CP's pruning pay more as the team grows, and at what cost in success?
#
#   python -m eval paper --config scaling --out results/scaling                 # the run of record
#   python -m eval paper --config scaling --seed-set tuning --seeds 1 ...       # a probe on tuning seeds
#   python -m eval paper --config scaling --quick --out results/scaling-quick   # CI-sized, end to end
#
# The games: qcp/CoopNav-N-v0 (qcp_envs/coop_nav_v0.py), N robots on the grid g(N) = ceil(sqrt(16 N / 3)),
# the smallest square grid whose robot density N / g^2 is at most CoopNav-3's 3/16 (2, 3 -> 4x4;
# 4 -> 5x5; 6 -> 6x6; 8 -> 7x7): the crowding stays at or below the paper's game's, so what varies
# is the team, not the congestion; N = 3 is the paper's CoopNav-3 itself (same id, same game).
# Absolute rewards are not comparable across sizes (the starting distances grow with the grid):
# the claims compare planners within a size, and their trends across sizes.
#
# The budget is per robot: a team decision is N searches, one per robot, of n_simulations each
# (the planners never enumerate joint actions; qcp_agents/uct.py), so "the same per-robot search
# budget" is the paper's 32 simulations at every N.
#
# Left out: the joint-action DQN (`dqn`, baselines/sb3.py BenchDQN on FlattenJointAction). Its
# action space is Discrete(5^N): at N = 8 its output layer alone is 256 x 390,625 = 100M weights
# (~400 MB, twice with the target network, plus Adam), and 49k steps of budget try each joint
# action 0.13 times on average; it was already the dearest line at N = 3 (70.7 CPU-s a run in the
# record of 4a41452). The centralised `ppo` (one MultiDiscrete head per robot) would run, but its
# policy grows with N; `ppo-shared` is the learner whose policy does not (one network for every
# robot, input 5N, output Discrete(5)).
#
# Budget: see the probe's figures at the end of this file.

experiment: scaling
description: "CoopNav with 2 to 8 robots: states, success and CPU per team decision against team size"
seeds:
  # disjoint from paper.yaml's (0-19, 100-119, 200-219, 300-319); a game's seeds differ from the
  # paper's anyway, the game key entering derive_seed
  tuning: 400-419
  evaluation: 500-509    # never run before the run of record
seed_set: evaluation
final_iterations: 5
eval_episodes: 10
plan_episodes: 5
reference: optimal
algorithms: [qcp, td-search, vanilla-uct, random-uct, ppo-shared]
extra_algorithms: []

kinds:
  ppo-shared: learner

defaults:
  # paper.yaml's layers, verbatim
  planner:
    policy_steps: 5
    n_simulations: 32
    learning: {refit: step}
  qcp:
    lambda_0: 0.5
    eps_admissible: 0.3
    admission: {lambda_schedule: quadratic}
  learner:
    timesteps_per_iteration: 1000
    log_every: 1000

# the largest first: the longest runs start first, so the two workers do not end on one long tail
games:
  coopnav8:
    env: qcp/CoopNav-8-v0
    label: CoopNav-8 (7x7)
    team_size: 8
    iterations: 49
    # value iteration: 1.8e13 states x 5^8 joint actions; refused (qcp_envs.optimal max_transitions)
    reference: none
  coopnav6:
    env: qcp/CoopNav-6-v0
    label: CoopNav-6 (6x6)
    team_size: 6
    iterations: 49
    reference: none   # 1.4e9 states x 15,625 joint actions
  coopnav4:
    env: qcp/CoopNav-4-v0
    label: CoopNav-4 (5x5)
    team_size: 4
    iterations: 49
    # 303,599 states x 625 joint actions = 1.9e8 pairs from each start (~9 GiB), ~100 starts: the
    # exact optimum stops here (docs/envs.md, "Team sizes")
    reference: none
  coopnav3:
    env: qcp/CoopNav-3-v0
    label: CoopNav-3 (4x4)
    team_size: 3
    iterations: 49
    reference: optimal   # 3,359 states x 125 per start
  coopnav2:
    env: qcp/CoopNav-2-v0
    label: CoopNav-2 (4x4)
    team_size: 2
    iterations: 49
    reference: optimal   # 239 states x 25 per start

# The claims, stated before any run (eval/claims.py claims_from_config; seeds paired within a size,
# sizes resampled independently in the across-size tests). Decided by the same three-way tests as
# the paper's: HELD / NOT HELD / INCONCLUSIVE on a 95 % paired bootstrap interval.
claims:
  - id: scaling-qcp-fewer-states-every-n
    claim: "Q-CP expands remarkably fewer states than vanilla-UCT at every N"
    definition: "per size, Q-CP / vanilla-UCT states expanded from iteration 2 on (per seed) <= 0.75; all sizes"
    kind: states_ratio
    a: qcp
    b: vanilla-uct
    side: "<="
    threshold: 0.75
  - id: scaling-states-ratio-does-not-grow
    claim: "Q-CP's states ratio to vanilla-UCT does not grow with N"
    definition: "least-squares slope of the per-size mean states ratio on log2 N (per doubling of N) <= +0.05"
    kind: trend
    a: qcp
    b: vanilla-uct
    of: {kind: states_ratio}
    side: "<="
    threshold: 0.05
  - id: scaling-qcp-success-within-005
    claim: "Q-CP's searched success stays within 0.05 of vanilla-UCT's at every N"
    definition: "per size, Q-CP - vanilla-UCT success by plan (per seed) >= -0.05; all sizes"
    kind: success_difference
    a: qcp
    b: vanilla-uct
    side: ">="
    threshold: -0.05
  - id: scaling-qcp-reward-comparable
    claim: "Q-CP's reward is comparable to vanilla-UCT's at every N"
    definition: "per size, (Q-CP - vanilla-UCT) final reward / vanilla-UCT's >= -0.10; all sizes"
    kind: reward_relative
    a: qcp
    b: vanilla-uct
    side: ">="
    threshold: -0.10
  - id: scaling-qcp-time-exponent
    claim: "Q-CP's CPU per team decision grows no faster with N than vanilla-UCT's"
    definition: "log-log slope on N of Q-CP's mean CPU per team decision minus vanilla-UCT's <= 0"
    kind: exponent
    a: qcp
    b: vanilla-uct
    side: "<="
    threshold: 0.0
  - id: scaling-random-poor
    claim: "random-UCT performs poorly at every N"
    definition: "per size, (random-UCT - Q-CP) final reward / Q-CP's < -0.10; all sizes"
    kind: reward_relative
    a: random-uct
    b: qcp
    side: "<"
    threshold: -0.10
  - id: scaling-qcp-beats-shared-ppo-at-8
    claim: "Q-CP's episode reward exceeds parameter-shared PPO's at N = 8"
    # Q-CP's episodes are acted by its searches (plan_reward), PPO's by its greedy policy
    # (eval_reward): the comparison a user choosing between the two makes
    definition: "at N = 8, Q-CP - ppo-shared mean per-step episode reward > 0"
    kind: difference
    column: episode_reward
    a: qcp
    b: ppo-shared
    games: [coopnav8]
    side: ">"
    threshold: 0.0

# --quick: the same pipeline, small enough for CI (2 sizes, 2 seeds, 3 iterations, small searches)
quick:
  seeds: {tuning: 400-401, evaluation: 500-501}
  final_iterations: 2
  eval_episodes: 2
  plan_episodes: 2
  defaults:
    planner: {policy_steps: 3, n_simulations: 4, rollout: {length: 4}}
    learner:
      timesteps_per_iteration: 200
      log_every: 200
  games:
    coopnav8: {iterations: 3}
    coopnav6: {iterations: 3}
    coopnav4: {iterations: 3}
    coopnav3: {iterations: 3}
    coopnav2: {iterations: 3}
