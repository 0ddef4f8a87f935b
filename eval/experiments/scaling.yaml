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
# Budget: the issue asks for about an hour on this 2-core machine, with 10 evaluation seeds at every
# size (its floor: no seeds are cut). The probe and the cuts it led to are at the end of this file.

experiment: scaling
description: "CoopNav with 2 to 8 robots: states, success and CPU per team decision against team size"
seeds:
  # disjoint from paper.yaml's (0-19, 100-119, 200-219, 300-319); a game's seeds differ from the
  # paper's anyway, the game key entering derive_seed
  tuning: 400-419
  evaluation: 600-609    # never run before the run of record (500-509 were passed over: a --quick run once played 500-501)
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
    iterations: 30   # budget cut 2 (below): 30 windows of 1,000 team steps, not the planners' 49

# the largest first: the longest runs start first, so the two workers do not end on one long tail
games:
  coopnav8:
    env: qcp/CoopNav-8-v0
    label: CoopNav-8 (7x7)
    team_size: 8
    iterations: 49
    plan_episodes: 3   # budget cut 1 (below)
    # value iteration: 1.8e13 states x 5^8 joint actions; refused (qcp_envs.optimal max_transitions)
    reference: none
  coopnav6:
    env: qcp/CoopNav-6-v0
    label: CoopNav-6 (6x6)
    team_size: 6
    iterations: 49
    plan_episodes: 3   # budget cut 1 (below)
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

# --quick: the same pipeline, small enough for CI (5 sizes, 2 seeds, 3 iterations, small searches).
# Both of its sets lie inside the tuning seeds: a quick run never plays an evaluation seed's episodes
quick:
  seeds: {tuning: 400-401, evaluation: 402-403}
  final_iterations: 2
  eval_episodes: 2
  plan_episodes: 2
  defaults:
    planner: {policy_steps: 3, n_simulations: 4, rollout: {length: 4}}
    learner:
      timesteps_per_iteration: 200
      log_every: 200
      iterations: 3
  games:
    coopnav8: {iterations: 3, plan_episodes: 2}
    coopnav6: {iterations: 3, plan_episodes: 2}
    coopnav4: {iterations: 3}
    coopnav3: {iterations: 3}
    coopnav2: {iterations: 3}

# ---------------------------------------------------------------------------------------------------
# The budget probe (2026-12-24, tuning seed 400, commit of issue 40's branch, 2 workers on a machine
# shared with three other sessions: load 4-7 on 2 cores, so wall times were 3-7x the CPU seconds;
# only CPU seconds are used below). Run on the two largest sizes only, the full probe projecting
# past 25 minutes under that load; N = 2-4 are extrapolated:
#
#   python -m eval paper --config scaling --seed-set tuning --seeds 1 --games coopnav8 coopnav6 \
#          --out results/scaling-probe --workers 2
#
# CPU seconds per run (training + searched episodes), at 49 learner windows and 5 plan episodes:
#   N = 8 (7x7): ppo-shared 120.8; vanilla-uct 88.0 (66 training + 22 plan episodes); random-uct 41.8;
#                qcp 143.6 and td-search 140.7 *with* the cold compile of the search (each was its
#                worker's first planner run; about 110 s of it), so about 30 each without
#   N = 6 (6x6): ppo-shared 95.3; qcp 15.9; td-search 14.7; random-uct 19.8; vanilla-uct 32.8
# Per seed, all five algorithms: about 311 CPU-s at N = 8 and 179 at N = 6. ppo-shared came out
# about 30 % dearer than planned, the planners as planned. Extrapolated from the plan's model
# with ppo-shared's +30 %: about 107 at N = 4, 75 at N = 3 and 50 at N = 2, so about 720 CPU-s a
# seed and 7,200 for 10 seeds, plus about 60 for the reference rows. At the record's wall/CPU
# ratio with 2 workers (0.64), that is about 78 minutes: over the hour.
#
# The search's cold compile (about 110 CPU-s under load) is counted in the CPU seconds of each
# worker's FIRST planner run, here coopnav8's qcp and td-search: it would inflate Q-CP's CPU per
# decision at N = 8 and bias claim 5 against it. A scaling sweep therefore compiles each planner's
# search in the driver before its first run (eval/scaling.py warm_search; cached on disk, one for
# every N), so every run loads the compiled search in about a second.
#
# Cuts, in the order planned before the probe:
#   1. plan_episodes 5 -> 3 at N >= 6 (games.coopnav8/coopnav6): saves about 270 CPU-s
#   2. the learner's windows 49 -> 30 (defaults.learner.iterations): saves about 1,360 CPU-s
# which leave about 5,650 CPU-s: about 60 minutes of wall time on an unloaded machine with the
# search compiled beforehand. The reserve cut, not taken: 3. the planners' iterations 49 -> 30
# (about 1,150 CPU-s more, to about 50 minutes), to be chosen on tuning seeds from where the N = 3
# and N = 8 reward curves flatten.
#
# What the probe also showed (one tuning seed, not a result): at N = 8 Q-CP's, TD-search's and
# random-UCT's searched episodes never succeeded (success by plan 0.0) and vanilla-UCT's did in 0.6;
# at N = 6 Q-CP's and TD-search's 0.0. Claim 3 (success within 0.05) may well not hold; that would be
# the finding. The claims stay as stated.
