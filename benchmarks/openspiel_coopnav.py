"""The planning problem of one CoopNav-3 search as an OpenSpiel game, so that OpenSpiel's MCTS can be
timed on the very problem our search solves (benchmarks/search_bench.py).

Robot 0 chooses among its 5 actions; its teammates idle; then a chance node draws the executed joint
action (each robot's action replaced by a uniform one with probability ``slip_prob``, the game's
5% slips: 125 outcomes); the model steps; the reward is the team reward. The game ends at success
or after ``max_moves`` of robot 0's moves (the search horizon plus the roll-out cap), and pays
the summed team reward at its end (OpenSpiel's MCTS wants terminal rewards). Only the
benchmark uses it; it needs ``open_spiel`` (``pip install open_spiel``).
"""

from __future__ import annotations

import itertools

import numpy as np
import pyspiel

from qcp_envs.scenarios.coop_nav import CoopNavScenario

SHORT_NAME = "qcp_coopnav_robot0"
N_AGENTS, N_ACTIONS = 3, 5

_GAME_TYPE = pyspiel.GameType(
    short_name=SHORT_NAME,
    long_name="qcp-bench CoopNav-3, robot 0 planning with idle teammates",
    dynamics=pyspiel.GameType.Dynamics.SEQUENTIAL,
    chance_mode=pyspiel.GameType.ChanceMode.EXPLICIT_STOCHASTIC,
    information=pyspiel.GameType.Information.PERFECT_INFORMATION,
    utility=pyspiel.GameType.Utility.GENERAL_SUM,
    reward_model=pyspiel.GameType.RewardModel.TERMINAL,  # MCTSBot's requirement: the summed team reward at the end
    max_num_players=1,
    min_num_players=1,
    provides_information_state_string=False,
    provides_information_state_tensor=False,
    provides_observation_string=False,
    provides_observation_tensor=False,
    parameter_specification={"max_moves": 12},
)


class CoopNavGame(pyspiel.Game):
    """Counts the model steps its states take (``model_steps``)."""

    def __init__(self, params=None):
        params = {"max_moves": 12, **(params or {})}
        self.max_moves = int(params["max_moves"])
        super().__init__(_GAME_TYPE, pyspiel.GameInfo(
            num_distinct_actions=N_ACTIONS, max_chance_outcomes=N_ACTIONS ** N_AGENTS, num_players=1,
            min_utility=0.0, max_utility=float(self.max_moves), utility_sum=None,
            max_game_length=2 * self.max_moves), params)
        self.model = CoopNavScenario()
        self.model_steps = 0
        joints = np.array(list(itertools.product(range(N_ACTIONS), repeat=N_AGENTS)), dtype=np.int64)
        self.joint_actions = joints
        keep, other = 1.0 - self.model.slip_prob, self.model.slip_prob / N_ACTIONS
        self.outcomes = []  # per own action: [(outcome index, probability)] of the executed joint actions
        for own in range(N_ACTIONS):
            chosen = np.array([own] + [0] * (N_AGENTS - 1))
            p = np.prod(np.where(joints == chosen, keep + other, other), axis=1)
            self.outcomes.append([(int(i), float(q)) for i, q in enumerate(p)])
        self.root = None

    def new_initial_state(self):
        return CoopNavState(self, self.root)


class CoopNavState(pyspiel.State):
    def __init__(self, game, state):
        super().__init__(game)
        self._state = np.array(state, dtype=np.float64)
        self._own = None  # robot 0's chosen action while the chance node is pending
        self._moves = 0
        self._done = False
        self._reward = 0.0
        self._return = 0.0

    def current_player(self):
        if self._done:
            return pyspiel.PlayerId.TERMINAL
        return pyspiel.PlayerId.CHANCE if self._own is not None else 0

    def _legal_actions(self, player):
        return list(range(N_ACTIONS))

    def chance_outcomes(self):
        return self.get_game().outcomes[self._own]

    def _apply_action(self, action):
        game = self.get_game()
        if self._own is None:
            self._own = int(action)
            self._reward = 0.0
            return
        joint = game.joint_actions[action][None]
        next_state, reward, success = game.model.dynamics(self._state[None], joint)
        game.model_steps += 1
        self._state = next_state[0]
        self._reward = float(reward[0])
        self._return += self._reward
        self._own = None
        self._moves += 1
        self._done = bool(success[0]) or self._moves >= game.max_moves

    def _action_to_string(self, player, action):
        return f"joint {action}" if player == pyspiel.PlayerId.CHANCE else f"robot_0 {action}"

    def is_terminal(self):
        return self._done

    def returns(self):
        return [self._return if self._done else 0.0]

    def __str__(self):
        return str(self._state.astype(int).tolist())


if SHORT_NAME not in pyspiel.registered_names():
    pyspiel.register_game(_GAME_TYPE, CoopNavGame)
